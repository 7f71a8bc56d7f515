import numpy as np
import pytest
import torch

from mspr_torch.data import frame_tolerance_mask, load_vpr_bench_mask, metre_tolerance_mask


def test_frame_tolerance_matches_loop():
    mask = frame_tolerance_mask(7, 7, 2)
    for q in range(7):
        for r in range(7):
            assert bool(mask[q, r]) == (abs(q - r) <= 2)


def test_frame_tolerance_rejects_mismatched_counts():
    with pytest.raises(ValueError, match="5 query vs 6 reference"):
        frame_tolerance_mask(5, 6, 2)


def test_metre_tolerance_matches_loop():
    rng = np.random.default_rng(0)
    q, r = rng.uniform(0, 100, (9, 2)), rng.uniform(0, 100, (11, 2))
    mask = metre_tolerance_mask(q, r, 30.0)
    for i in range(9):
        for j in range(11):
            assert bool(mask[i, j]) == (np.linalg.norm(q[i] - r[j]) <= 30.0)


def _write_gt(path, rows):
    arr = np.empty((len(rows), 2), dtype=object)
    for i, (q, refs) in enumerate(rows):
        arr[i, 0], arr[i, 1] = q, list(refs)
    np.save(path, arr, allow_pickle=True)


def test_vpr_bench_file_clips_out_of_range_with_warning(tmp_path):
    path = tmp_path / "gt.npy"
    _write_gt(path, [(0, [0, 1]), (1, [0, 1, 2]), (2, [1, 2, 3, 4])])
    with pytest.warns(UserWarning, match="clipped 2 reference indices"):
        mask = load_vpr_bench_mask(path, 3, 3)
    expected = torch.tensor([[1, 1, 0], [1, 1, 1], [0, 1, 1]], dtype=torch.bool)
    assert torch.equal(mask, expected)


def test_vpr_bench_file_rejects_query_out_of_range(tmp_path):
    path = tmp_path / "gt.npy"
    _write_gt(path, [(5, [0])])
    with pytest.raises(ValueError, match="query index 5"):
        load_vpr_bench_mask(path, 3, 3)


def test_vpr_bench_file_corrupt(tmp_path):
    path = tmp_path / "gt.npy"
    path.write_bytes(b"not numpy")
    with pytest.raises(ValueError, match="could not read ground-truth file"):
        load_vpr_bench_mask(path, 3, 3)
