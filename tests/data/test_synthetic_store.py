"""Rendered demo routes kept on disk: a hit gives the render's arrays, anything that
changes the render misses, and an unreadable entry is rendered again."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from mspr_torch.data.synthetic import load_synthetic
from mspr_torch.data.synthetic import store
from mspr_torch.files import leftover_temp_files

SMALL = dict(n_frames=40, image_size=(24, 32), train_conditions=[0.5])


def _assert_same(a, b):
    assert a.name == b.name and a.tolerance == b.tolerance
    assert torch.equal(a.ground_truth, b.ground_truth)
    assert len(a.training) == len(b.training)
    for ra, rb in zip((a.reference, a.query, *a.training), (b.reference, b.query, *b.training)):
        assert ra.name == rb.name
        for field in ("frames", "positions_m", "timestamps_s", "odometry_m"):
            x, y = getattr(ra, field), getattr(rb, field)
            assert (x is None) == (y is None), field
            if x is not None:
                assert x.dtype == y.dtype and np.array_equal(x, y), (ra.name, field)


@pytest.fixture(scope="module")
def fresh():
    return load_synthetic(**SMALL)


def test_a_kept_route_reads_back_as_rendered(fresh, tmp_path, caplog):
    first = load_synthetic(**SMALL, cache_dir=tmp_path)
    _assert_same(first, fresh)
    entries = list(tmp_path.glob("*.npz"))
    assert len(entries) == 1 and not leftover_temp_files(tmp_path)
    with caplog.at_level(logging.INFO, logger="mspr_torch.data.synthetic.loader"):
        again = load_synthetic(**SMALL, cache_dir=tmp_path)
    assert "rendered earlier" in caplog.text
    _assert_same(again, fresh)


def test_other_arguments_miss(tmp_path):
    load_synthetic(**SMALL, cache_dir=tmp_path)
    other = load_synthetic(**{**SMALL, "seed": 1}, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    _assert_same(other, load_synthetic(**{**SMALL, "seed": 1}))


def test_a_changed_renderer_misses(monkeypatch):
    args = {"n_frames": 40, "seed": 0}
    key = store.route_key(args)
    assert store.route_key(dict(args)) == key
    monkeypatch.setattr(store, "_renderer_digest", lambda: "another renderer")
    assert store.route_key(args) != key
    monkeypatch.setattr(store.np, "__version__", "0.0")
    assert store.route_key(args) != key


@pytest.mark.parametrize("damage", ["truncate", "garbage", "other_key"])
def test_an_unreadable_entry_is_rendered_again(fresh, tmp_path, caplog, damage):
    load_synthetic(**SMALL, cache_dir=tmp_path)
    (entry,) = tmp_path.glob("*.npz")
    if damage == "truncate":
        entry.write_bytes(entry.read_bytes()[:1000])
    elif damage == "garbage":
        entry.write_bytes(b"not a zip file")
    else:  # an entry written under another key at this path
        store.save_pair(entry, fresh, "0" * 64)
    with caplog.at_level(logging.WARNING, logger="mspr_torch.data.synthetic.store"):
        pair = load_synthetic(**SMALL, cache_dir=tmp_path)
    assert "cannot be read" in caplog.text and str(entry) in caplog.text
    _assert_same(pair, fresh)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mspr_torch.data.synthetic.store"):
        _assert_same(load_synthetic(**SMALL, cache_dir=tmp_path), fresh)  # replaced: read cleanly now
    assert "cannot be read" not in caplog.text
