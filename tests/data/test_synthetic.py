"""The demo route: determinism, geometry, ground truth, export, and the properties that
make it a meaningful place-recognition benchmark (aliasing that sequences resolve)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mspr_torch.data import list_images, load_image, metre_tolerance_mask
from mspr_torch.data.geo import read_positions_csv
from mspr_torch.data.synthetic import load_synthetic
from mspr_torch.data.writers import save_as_folders

SMALL = dict(n_frames=120, image_size=(48, 64))


@pytest.fixture(scope="module")
def default_pair():
    return load_synthetic()


@pytest.fixture(scope="module")
def small_pair():
    return load_synthetic(**SMALL)


def _features(frames: np.ndarray) -> np.ndarray:
    """(N, 768) grayscale 24x32 thumbnails, zero-mean and unit-norm."""
    g = np.stack(
        [cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), (32, 24), interpolation=cv2.INTER_AREA) for f in frames]
    ).reshape(len(frames), -1).astype(np.float64)
    g -= g.mean(axis=1, keepdims=True)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def _sequence_cost(dist: np.ndarray, length: int, ratios: np.ndarray) -> np.ndarray:
    """(Q, R) mean distance along the best straight line through the window ending at (q, r).

    Query frame q - k is compared with reference frame r - round(v * k) for each speed
    ratio v; the best ratio wins. Windows that leave the matrix cost inf.
    """
    n_q, n_r = dist.shape
    best = np.full((n_q, n_r), np.inf)
    steps = np.arange(length)
    for v in ratios:
        back = np.rint(v * steps).astype(int)  # reference frames back for k query frames back
        cost = np.zeros((n_q, n_r))
        for k, b in zip(steps, back):
            qi = np.clip(np.arange(n_q) - k, 0, n_q - 1)
            ri = np.clip(np.arange(n_r) - b, 0, n_r - 1)
            cost += dist[qi][:, ri]
        cost[:, np.arange(n_r) < back[-1]] = np.inf
        best = np.minimum(best, cost / length)
    best[: length - 1] = np.inf
    return best


def test_same_seed_same_arrays_other_seed_differs(small_pair):
    again = load_synthetic(**SMALL)
    for a, b in ((small_pair.reference, again.reference), (small_pair.query, again.query)):
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.positions_m, b.positions_m)
        np.testing.assert_array_equal(a.odometry_m, b.odometry_m)
    assert torch.equal(small_pair.ground_truth, again.ground_truth)
    other = load_synthetic(seed=1, **SMALL)
    assert not np.array_equal(other.reference.frames, small_pair.reference.frames)
    assert not np.allclose(other.reference.positions_m, small_pair.reference.positions_m)


def test_shapes_dtypes_and_counts(default_pair):
    ref, qry = default_pair.reference, default_pair.query
    assert ref.frames.shape == (600, 96, 128, 3) and ref.frames.dtype == np.uint8
    assert qry.frames.shape[1:] == (96, 128, 3) and qry.frames.dtype == np.uint8
    assert len(qry) != len(ref)  # varying query speed: frames are not one-to-one
    for route in (ref, qry):
        assert route.positions_m.shape == (len(route), 2)
        assert route.timestamps_s.shape == route.odometry_m.shape == (len(route),)
        assert np.all(np.diff(route.odometry_m) > 0)
    assert tuple(default_pair.ground_truth.shape) == (len(qry), len(ref))
    assert default_pair.tolerance == {"metres": 3.0}
    # Images are not blank: real structure in every frame.
    assert ref.frames.reshape(600, -1).std(axis=1).min() > 20


def test_positions_spacing_speed_and_ground_truth(default_pair):
    ref, qry = default_pair.reference, default_pair.query
    ref_steps = np.linalg.norm(np.diff(ref.positions_m, axis=0), axis=1)
    np.testing.assert_allclose(ref_steps, 1.0, atol=0.02)  # 1 m spacing along the path
    qry_steps = np.linalg.norm(np.diff(qry.positions_m, axis=0), axis=1)
    # Query speed within 0.7..1.3 x (measured 0.80..1.23 m per frame, including the
    # smooth lateral drift), so query frames are not one-to-one with the reference.
    assert 0.65 < qry_steps.min() < 0.9 and 1.1 < qry_steps.max() < 1.35
    # The path never comes back near itself: far-apart frames are far apart.
    d = np.linalg.norm(ref.positions_m[:, None] - ref.positions_m[None], axis=2)
    idx = np.arange(600)
    assert d[np.abs(idx[:, None] - idx[None]) > 10].min() > 5.0
    expected = metre_tolerance_mask(qry.positions_m, ref.positions_m, 3.0)
    assert torch.equal(default_pair.ground_truth, expected)
    assert bool(default_pair.has_ground_truth.all())
    assert 4 <= default_pair.ground_truth.sum(dim=1).float().mean() <= 6.5  # about +-2.8 frames


def test_consecutive_frames_overlap_smoothly(default_pair):
    f = _features(default_pair.reference.frames)
    dist = [(2.0 - 2.0 * (f[k:] * f[:-k]).sum(axis=1)).mean() for k in (1, 3, 10)]
    # Measured 0.75, 1.12, 1.68 (2 = uncorrelated): thumbnails decorrelate over about the
    # 14 m of facade a frame sees, continuously with position.
    assert dist[0] < 0.8 * dist[1] < 0.8 * 0.8 * dist[2]
    assert dist[2] > 1.4


def test_query_appearance_differs_from_reference(default_pair):
    ref, qry = default_pair.reference, default_pair.query
    d = np.linalg.norm(qry.positions_m[:, None] - ref.positions_m[None], axis=2)
    nearest = d.argmin(axis=1)
    diff = np.abs(qry.frames.astype(np.float32) - ref.frames[nearest].astype(np.float32)).mean()
    # Measured 73 grey levels (dusk, lane offset, noise); query mean brightness 0.45 x.
    assert diff > 45
    assert qry.frames.mean() < 0.8 * ref.frames.mean()  # darker


def test_aliasing_defeats_single_frames_and_sequences_resolve_it(default_pair):
    ref, qry = default_pair.reference, default_pair.query
    gt = default_pair.ground_truth.numpy()
    dist = 2.0 - 2.0 * _features(qry.frames) @ _features(ref.frames).T  # (Q, R)
    queries = np.arange(47, len(qry))  # those with a full 48-frame window
    single = gt[queries, dist[queries].argmin(axis=1)].mean()
    seq = _sequence_cost(dist, 48, np.linspace(0.7, 1.3, 7))
    sequence = gt[queries, seq[queries].argmin(axis=1)].mean()
    # Measured R@1 (seed 0): single frame 0.75, 48-frame sequence 0.95 (seed 1: 0.67 -> 0.96;
    # docs/design.md, "The demo route").
    # Single frames fail inside the repeated motifs and across the day/dusk change.
    assert single < 0.82
    assert sequence > 0.9
    assert sequence > single + 0.15


def test_without_aliasing_or_appearance_change_single_frames_are_easy():
    pair = load_synthetic(n_frames=300, aliasing=0.0, appearance_change=0.0)
    gt = pair.ground_truth.numpy()
    dist = 2.0 - 2.0 * _features(pair.query.frames) @ _features(pair.reference.frames).T
    single = gt[np.arange(len(gt)), dist.argmin(axis=1)].mean()
    assert single > 0.85  # the difficulty above comes from aliasing and appearance change


def test_save_as_folders_round_trip(small_pair, tmp_path):
    out = save_as_folders(small_pair, tmp_path / "demo")
    for route, folder, csv_path in (
        (small_pair.reference, out.reference_dir, out.reference_positions),
        (small_pair.query, out.query_dir, out.query_positions),
    ):
        files = list_images(folder)
        assert [p.name for p in files] == [f"{i:06d}.png" for i in range(len(route))]
        np.testing.assert_array_equal(load_image(files[5]), route.frames[5])  # PNG is lossless
        assert csv_path.read_text().splitlines()[0] == "x,y"
        values, kind = read_positions_csv(csv_path)
        assert kind == "xy"
        np.testing.assert_allclose(values, route.positions_m, atol=1e-4)


def test_folders_loader_reads_the_export(small_pair, tmp_path):
    from mspr_torch.data.loaders import load_folders

    out = save_as_folders(small_pair, tmp_path / "demo")
    pair = load_folders(
        reference_dir=out.reference_dir, query_dir=out.query_dir,
        reference_positions=out.reference_positions, query_positions=out.query_positions,
        tolerance_m=3.0,
    )
    assert torch.equal(pair.ground_truth, small_pair.ground_truth)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"n_frames": 1}, "n_frames"),
        ({"image_size": (8, 64)}, "image_size"),
        ({"query_speed_range": (1.3, 0.7)}, "query_speed_range"),
        ({"aliasing": 1.0}, "aliasing"),
        ({"appearance_change": -0.1}, "appearance_change"),
        ({"tolerance_m": 0.0}, "tolerance_m"),
    ],
)
def test_bad_arguments_name_the_argument(kwargs, word):
    with pytest.raises(ValueError, match=word):
        load_synthetic(**kwargs)
