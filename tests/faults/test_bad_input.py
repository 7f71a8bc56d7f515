"""Bad inputs a user hits: each one fails with one clear error naming the thing and
what was expected (or recovers as documented), never with a trace from deep inside
torch or numpy.

Covers damaged feature caches, positions CSVs, ground-truth files, image folders and
images, and NaN/inf features on their way into PCA and into matching.
"""

from __future__ import annotations

import logging
import math
import re

import cv2
import numpy as np
import pytest
import torch

from mspr_torch.data import ImageDecodeError, Route, RoutePair
from mspr_torch.data.geo import read_positions_csv
from mspr_torch.data.ground_truth import load_vpr_bench_mask
from mspr_torch.data.loaders import load_folders
from mspr_torch.distances import check_finite_frames
from mspr_torch.features.extract import (
    cache_key,
    cache_path,
    extract_features,
    read_cache,
    write_cache,
)
from mspr_torch.features.pca import PCA
from mspr_torch.features.pixels import PixelsBackbone
from mspr_torch.heads import HeadBank
from mspr_torch.matching import SequenceMatcher
from mspr_torch.methods import build_inputs
from mspr_torch.scales import Scale

CPU = torch.device("cpu")


# ----------------------------------------------------------------------------- fixtures

def write_images(folder, n, seed=0, size=(24, 32)):
    """n random PNGs ``000.png``... in a new folder; returns their paths."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        p = folder / f"{i:03d}.png"
        cv2.imwrite(str(p), rng.integers(0, 255, (*size, 3), dtype=np.uint8))
        paths.append(p)
    return paths


def write_csv(path, text):
    path.write_text(text)
    return path


def xy_csv(path, n):
    """A valid metres CSV of n frames 1 m apart."""
    return write_csv(path, "x,y\n" + "".join(f"{i}.0,0.0\n" for i in range(n)))


@pytest.fixture
def folders(tmp_path):
    """Two folders of 5 images each."""
    write_images(tmp_path / "ref", 5)
    write_images(tmp_path / "qry", 5, seed=1)
    return tmp_path / "ref", tmp_path / "qry"


def array_route(name, n, seed=0, spacing_m=None):
    """A route of n random 8x8 frames, with positions ``spacing_m`` apart when given."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)
    pos = None if spacing_m is None else np.stack([np.arange(n) * spacing_m, np.zeros(n)], 1)
    return Route(name, frames=frames, positions_m=pos)


def toy_pair(n_ref=40, n_qry=40, qry_spacing_m=None):
    """A reference and a query with all-False ground truth (methods never read it)."""
    spacing = None if qry_spacing_m is None else 1.0
    ref = array_route("day", n_ref, spacing_m=spacing)
    qry = array_route("dusk", n_qry, seed=1, spacing_m=qry_spacing_m)
    return RoutePair("toy", ref, qry, torch.zeros(n_qry, n_ref, dtype=torch.bool))


def toy_features(pair, dim=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(len(pair.reference), dim, generator=g),
            torch.randn(len(pair.query), dim, generator=g))


def inputs_for(pair, ref, qry, sizes=(4, 8)):
    bank = HeadBank([Scale(size=s, offsets=1) for s in sizes], in_dim=ref.shape[1])
    return build_inputs(pair, ref, qry, bank, SequenceMatcher(top_k=3), CPU)


# ------------------------------------------------------------------------- feature cache

def cached_route(tmp_path):
    """Features of a small array route, cached in ``tmp_path``; (route, backbone, path, features)."""
    route = array_route("cached", 12, seed=4)
    backbone = PixelsBackbone(image_size=(12, 16))
    feats = extract_features(route, backbone, cache_dir=tmp_path, progress=False)
    key, _ = cache_key(route, backbone)
    return route, backbone, cache_path(tmp_path, route, backbone, key), feats


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_damaged_feature_cache_is_rebuilt_with_a_warning_naming_it(tmp_path, caplog, damage):
    route, backbone, path, fresh = cached_route(tmp_path)
    raw = path.read_bytes()
    rng = np.random.default_rng(7)
    # truncated: a write cut short; garbage: random bytes of the same size
    path.write_bytes(raw[: len(raw) // 2] if damage == "truncated" else rng.bytes(len(raw)))
    with caplog.at_level(logging.WARNING, logger="mspr_torch.features.extract"):
        again = extract_features(route, backbone, cache_dir=tmp_path, progress=False)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(str(path) in w and "rebuilding" in w for w in warnings), warnings
    torch.testing.assert_close(again, fresh, rtol=0, atol=0)
    # the rebuilt file is whole again: it reads back without a rebuild
    key, _ = cache_key(route, backbone)
    torch.testing.assert_close(read_cache(path, key=key, shape=tuple(fresh.shape)), fresh, rtol=0, atol=0)


def test_feature_cache_with_a_header_of_the_wrong_type_is_rebuilt(tmp_path, caplog):
    # magic and a JSON header that parses, but to a list: a hand-made or foreign file
    route, backbone, path, fresh = cached_route(tmp_path)
    head = b"[1, 2]"
    path.write_bytes(b"MSPRFEAT" + len(head).to_bytes(4, "little") + head)
    with caplog.at_level(logging.WARNING, logger="mspr_torch.features.extract"):
        again = extract_features(route, backbone, cache_dir=tmp_path, progress=False)
    assert any(str(path) in r.getMessage() for r in caplog.records)
    torch.testing.assert_close(again, fresh, rtol=0, atol=0)


def test_feature_cache_holding_nan_is_rebuilt(tmp_path, caplog):
    # a whole, checksummed file whose values are not finite (cached by an older version)
    route, backbone, path, fresh = cached_route(tmp_path)
    key, key_data = cache_key(route, backbone)
    poisoned = fresh.clone()
    poisoned[5, 1] = float("nan")
    write_cache(path, poisoned, key=key, key_data=key_data)
    with caplog.at_level(logging.WARNING, logger="mspr_torch.features.extract"):
        again = extract_features(route, backbone, cache_dir=tmp_path, progress=False)
    assert any(f"{path}: features hold NaN or inf (first at frame 5)" in r.getMessage() for r in caplog.records)
    torch.testing.assert_close(again, fresh, rtol=0, atol=0)


class NaNAtFrame(PixelsBackbone):
    """Pixels whose features of one frame are NaN (a backbone failing on one image)."""

    def __init__(self, bad_frame: int, **kwargs):
        super().__init__(**kwargs)
        self.bad_frame, self.seen = bad_frame, 0

    def forward(self, images):
        y = super().forward(images)
        hit = self.bad_frame - self.seen
        if 0 <= hit < len(y):
            y[hit, 0] = float("nan")
        self.seen += len(y)
        return y


def test_backbone_returning_nan_names_the_frame_and_file_and_caches_nothing(tmp_path):
    paths = write_images(tmp_path / "qry", 6)
    route = Route("dusk", frames=paths)
    cache = tmp_path / "cache"
    expected = f"NaNAtFrame returned NaN or inf features for frame 4 of route 'dusk' ({paths[4]})"
    with pytest.raises(ValueError, match=re.escape(expected)):
        extract_features(route, NaNAtFrame(4, image_size=(12, 16)), batch_size=3, cache_dir=cache,
                         progress=False)
    assert not cache.exists() or list(cache.iterdir()) == []


# ------------------------------------------------------------------------ positions CSVs

@pytest.mark.parametrize("text,expected", [
    ("east,north\n0,0\n", r"expected a header with columns x,y \(metres\) or lat,lon"),
    ("", r"expected a header with columns x,y"),
    ("x,y\n0,0\n1,abc\n", r"line 3, column 'y': 'abc' is not a number; expected metres"),
    ("lat,lon\n52.1,\n", r"line 2, column 'lon': missing value; expected a number \(degrees\)"),
    ("x,y\n0,0\n\n1,nan\n", r"line 4: NaN or inf"),  # the blank line counts: the file's line
    ("x,y\n", r"no position rows"),
])
def test_bad_positions_csv_names_file_line_and_column(tmp_path, text, expected):
    path = write_csv(tmp_path / "pos.csv", text)
    with pytest.raises(ValueError, match=expected) as err:
        read_positions_csv(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("data", [bytes(range(256)) * 8, "lat,lon\n1,2\n\xe9,3\n".encode("latin-1")])
def test_binary_or_non_utf8_positions_csv_names_the_file(tmp_path, data):
    path = tmp_path / "pos.csv"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=re.escape(f"{path}: not a UTF-8 text file")):
        read_positions_csv(path)


def test_positions_csv_with_byte_order_mark_is_read(tmp_path):
    path = tmp_path / "pos.csv"
    path.write_bytes("\ufeffx,y\n1,2\n3,4\n".encode())
    values, kind = read_positions_csv(path)
    assert kind == "xy" and values.tolist() == [[1, 2], [3, 4]]


@pytest.mark.parametrize("which", ["reference", "query"])
def test_load_folders_names_the_bad_positions_csv(folders, tmp_path, which):
    ref_dir, qry_dir = folders
    good = {"reference": xy_csv(tmp_path / "ref.csv", 5), "query": xy_csv(tmp_path / "qry.csv", 5)}
    bad = write_csv(tmp_path / f"bad_{which}.csv", "x,y\n0,0\n1,1\n2,two\n3,3\n4,4\n")
    paths = {**good, which: bad}
    with pytest.raises(ValueError, match=re.escape(f"{bad}: line 4, column 'y': 'two' is not a number")):
        load_folders(reference_dir=ref_dir, query_dir=qry_dir, reference_positions=paths["reference"],
                     query_positions=paths["query"], tolerance_m=2.0)


def test_load_folders_names_a_positions_csv_with_the_wrong_row_count(folders, tmp_path):
    ref_dir, qry_dir = folders
    short = xy_csv(tmp_path / "qry.csv", 4)
    with pytest.raises(ValueError, match=re.escape(f"positions CSV {short} has 4 rows but its image "
                                                   f"folder has 5 images")):
        load_folders(reference_dir=ref_dir, query_dir=qry_dir,
                     reference_positions=xy_csv(tmp_path / "ref.csv", 5), query_positions=short,
                     tolerance_m=2.0)


# --------------------------------------------------------------------- ground-truth files

def save_rows(path, rows):
    arr = np.empty((len(rows), 2), dtype=object)
    for i, (q, refs) in enumerate(rows):
        arr[i, 0], arr[i, 1] = q, list(refs)
    np.save(path, arr, allow_pickle=True)
    return path


@pytest.mark.parametrize("bad_q", [5, -1, 100])
def test_ground_truth_naming_a_query_out_of_range_names_file_row_and_index(tmp_path, bad_q):
    path = save_rows(tmp_path / "gt.npy", [(0, [0, 1]), (1, [1]), (bad_q, [2])])
    with pytest.raises(ValueError, match=re.escape(f"{path}: row 2 names query index {bad_q}, outside 0..4")):
        load_vpr_bench_mask(path, n_query=5, n_reference=5)


def test_ground_truth_reference_out_of_range_is_clipped_with_a_warning(tmp_path):
    # the documented recovery: VPR-Bench's own GardensPoint file lists 200 and 201
    path = save_rows(tmp_path / "gt.npy", [(0, [0, 5, 6]), (4, [4])])
    with pytest.warns(UserWarning, match=re.escape(f"{path}: clipped 2 reference indices outside 0..4")):
        mask = load_vpr_bench_mask(path, n_query=5, n_reference=5)
    assert mask.nonzero().tolist() == [[0, 0], [4, 4]]


@pytest.mark.parametrize("content,expected", [
    ("dict", r"expected an array of rows \[query_index, \[reference indices\]\], got ndarray of shape \(\)"),
    ("fraction", r"row 0 holds non-integer indices"),
    ("flat", r"row 0 is not \[query_index, \[reference indices\]\]"),
    ("garbage", r"could not read ground-truth file"),
])
def test_malformed_ground_truth_file_is_named(tmp_path, content, expected):
    path = tmp_path / "gt.npy"
    if content == "dict":
        np.save(path, np.array({"0": [0]}, dtype=object), allow_pickle=True)
    elif content == "fraction":
        save_rows(path, [(0.5, [0])])
    elif content == "flat":
        np.save(path, np.arange(4))
    else:
        path.write_bytes(np.random.default_rng(0).bytes(300))
    with pytest.raises(ValueError, match=expected) as err:
        load_vpr_bench_mask(path, n_query=5, n_reference=5)
    assert str(path) in str(err.value)


def test_load_folders_names_a_ground_truth_file_out_of_range(folders, tmp_path):
    ref_dir, qry_dir = folders
    path = save_rows(tmp_path / "gt.npy", [(q, [q]) for q in range(6)])  # 6 rows, 5 queries
    with pytest.raises(ValueError, match=re.escape(f"{path}: row 5 names query index 5, outside 0..4")):
        load_folders(reference_dir=ref_dir, query_dir=qry_dir, ground_truth_file=path)


# ------------------------------------------------------------------- image folders, images

def test_empty_image_folder_is_named(tmp_path):
    ref = tmp_path / "ref"
    write_images(ref, 3)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here")
    with pytest.raises(FileNotFoundError, match=re.escape(f"image folder {empty} holds no image")):
        load_folders(reference_dir=ref, query_dir=empty)
    with pytest.raises(FileNotFoundError, match=re.escape(f"image folder not found: {tmp_path / 'nope'}")):
        load_folders(reference_dir=tmp_path / "nope", query_dir=ref)


def test_entries_named_like_images_that_are_not_files_are_reported(tmp_path, caplog):
    ref = tmp_path / "ref"
    write_images(ref, 3)
    (ref / "001b.png").mkdir()  # a folder named like an image
    (ref / "002b.png").symlink_to(tmp_path / "gone.png")  # a dangling link
    with caplog.at_level(logging.WARNING, logger="mspr_torch.data.images"):
        pair = load_folders(reference_dir=ref, query_dir=ref, tolerance_frames=0)
    assert len(pair.reference) == 3
    assert any("001b.png, 002b.png" in r.getMessage() and str(ref) in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
@pytest.mark.parametrize("num_workers", [0, 2])
def test_corrupt_image_is_named_by_extract_features(tmp_path, damage, num_workers):
    paths = write_images(tmp_path / "qry", 6, seed=2)
    write_images(tmp_path / "ref", 6)
    bad = paths[3]
    raw = bad.read_bytes()
    bad.write_bytes({"truncated": raw[: len(raw) // 2], "garbage": b"\x89PNG not really" * 20,
                     "empty": b""}[damage])
    pair = load_folders(reference_dir=tmp_path / "ref", query_dir=tmp_path / "qry")
    backbone = PixelsBackbone(image_size=(12, 16))
    extract_features(pair.reference, backbone, progress=False)  # the intact traverse is fine
    # decoding threads must hand the error over unchanged
    with pytest.raises(ImageDecodeError, match=re.escape(f"could not decode image {bad}")):
        extract_features(pair.query, backbone, batch_size=2, num_workers=num_workers, progress=False)


def test_image_deleted_after_loading_is_named(tmp_path):
    paths = write_images(tmp_path / "ref", 4)
    route = Route("ref", frames=paths)
    paths[2].unlink()
    with pytest.raises(ImageDecodeError, match=re.escape(f"image file not found: {paths[2]}")):
        extract_features(route, PixelsBackbone(image_size=(12, 16)), progress=False)


# --------------------------------------------------------------- NaN / inf in features

@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_pca_fit_names_the_first_non_finite_row(value):
    x = torch.randn(20, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x[7, 3] = value
    x[12, 0] = value
    with pytest.raises(ValueError, match=r"NaN or inf: first at row \(frame\) 7, column 3 .*2 of 20 rows"):
        PCA(n_components=2).fit(x)


@pytest.mark.parametrize("role", ["query", "reference"])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_features_reaching_matching_name_the_traverse_and_frame(role, value):
    pair = toy_pair()
    ref, qry = toy_features(pair)
    feats = {"reference": ref, "query": qry}[role]
    feats[17, 2] = value
    feats[30, 0] = value
    name = {"reference": "day", "query": "dusk"}[role]
    kind = "NaN" if math.isnan(value) else "inf"
    expected = f"{role} features of traverse {name!r} hold {kind}: first at frame 17, 2 of 40 frames"
    with pytest.raises(ValueError, match=re.escape(expected)):
        inputs_for(pair, ref, qry)


def test_finite_features_pass_the_guard():
    pair = toy_pair()
    ref, qry = toy_features(pair)
    inputs = inputs_for(pair, ref, qry)
    assert [s.size for s in inputs.learned] == [4, 8]


def test_features_with_the_wrong_frame_count_name_the_traverse():
    pair = toy_pair()
    ref, qry = toy_features(pair)
    expected = r"query features of traverse 'dusk' must be \(40, P\).*got \(39, 6\)"
    with pytest.raises(ValueError, match=expected):
        inputs_for(pair, ref, qry[:-1])


def test_check_finite_frames_counts_frames_over_leading_dims():
    x = torch.zeros(3, 10, 4)
    x[1, 6, 2] = float("nan")
    x[2, 4, 0] = float("nan")
    with pytest.raises(ValueError, match=r"emb hold NaN: first at frame 4, 2 of 10 frames"):
        check_finite_frames("emb", x)
    check_finite_frames("emb", torch.zeros(3, 10, 4))


# --------------------------------------------------- scales longer than the query

def test_scales_longer_than_the_resampled_query_are_skipped_with_a_warning(caplog):
    # 30 query frames 0.3 m apart: 8.7 m, so 9 one-metre steps after resampling
    pair = toy_pair(n_ref=60, n_qry=30, qry_spacing_m=0.3)
    ref, qry = toy_features(pair)
    with caplog.at_level(logging.WARNING, logger="mspr_torch.methods.inputs"):
        inputs = inputs_for(pair, ref, qry, sizes=(4, 12))
    assert inputs.index_space == "distance steps"
    assert [s.size for s in inputs.learned] == [4]
    assert any("windows [12] are longer than a traverse (9 query, 60 reference distance steps of 1.00 m, "
               "from 30 and 60 frames)" in r.getMessage() for r in caplog.records)


def test_every_scale_longer_than_the_resampled_query_is_an_error_naming_the_sizes():
    # 30 frames would fit the 12-frame window; the 9 distance steps do not
    pair = toy_pair(n_ref=60, n_qry=30, qry_spacing_m=0.3)
    ref, qry = toy_features(pair)
    with pytest.raises(ValueError, match=re.escape("every scale window [12, 24] is longer than the traverses "
                                                   "(9 query, 60 reference distance steps of 1.00 m, from 30 "
                                                   "and 60 frames)")):
        inputs_for(pair, ref, qry, sizes=(12, 24))
