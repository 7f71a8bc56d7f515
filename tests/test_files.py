"""mspr_torch.files.write_marked_block: the README tables' writer."""

from __future__ import annotations

from mspr_torch.files import write_marked_block


def test_marked_block_is_replaced_and_the_rest_kept(tmp_path):
    path = tmp_path / "README.md"
    path.write_text("intro\n<!-- t:begin -->\nold table\nold note\n<!-- t:end -->\noutro\n")
    write_marked_block(path, "<!-- t:begin -->", "<!-- t:end -->", "new table")
    assert path.read_text() == "intro\n<!-- t:begin -->\nnew table\n<!-- t:end -->\noutro\n"
    # a body holding regex replacement syntax is written as it is
    write_marked_block(path, "<!-- t:begin -->", "<!-- t:end -->", r"a \1 \g<0> b")
    assert r"a \1 \g<0> b" in path.read_text()


def test_marked_block_is_appended_to_a_file_without_markers(tmp_path):
    path = tmp_path / "README.md"
    path.write_text("intro\n")
    write_marked_block(path, "<!-- t:begin -->", "<!-- t:end -->", "table")
    assert path.read_text() == "intro\n\n<!-- t:begin -->\ntable\n<!-- t:end -->\n"
