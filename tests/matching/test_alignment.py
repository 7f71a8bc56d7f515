"""The monotone-alignment speed profile: the DP against a plain loop, causality, and
speeds recovered from a route whose speed keeps changing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mspr_torch.matching import SpeedSearch
from mspr_torch.matching.alignment import AlignmentProfile, align, path_slopes


def plain_align(dist: np.ndarray, step_penalty: float, restart_penalty: float, max_step: int):
    """The recursion of the module docstring, one cell at a time."""
    n_q, n_r = dist.shape
    z = (dist - dist.mean(1, keepdims=True)) / dist.std(1, ddof=1, keepdims=True)
    back = np.full((n_q, n_r), -1, dtype=np.int64)
    ends = np.zeros(n_q, dtype=np.int64)
    cost = z[0].copy()
    ends[0] = int(np.argmin(cost))
    for t in range(1, n_q):
        new = np.empty(n_r)
        restart = cost.min() + restart_penalty
        for p in range(n_r):
            best, arg = math.inf, -1
            for k in range(max_step + 1):
                if p - k >= 0 and cost[p - k] + step_penalty * abs(k - 1) < best:
                    best, arg = cost[p - k] + step_penalty * abs(k - 1), k
            if restart < best:
                best, arg = restart, -1
            new[p], back[t, p] = z[t, p] + best, arg
        cost = new - new.min()
        ends[t] = int(np.argmin(cost))
    return back, ends


def warped_distances(positions: np.ndarray, n_ref: int, noise: float, seed: int) -> torch.Tensor:
    """(Q, R) distances with a valley along ``positions`` (reference frame per query frame)."""
    g = np.random.default_rng(seed)
    p = np.arange(n_ref)[None, :]
    d = np.minimum((p - positions[:, None]) ** 2, 25.0) + noise * g.standard_normal((len(positions), n_ref))
    return torch.from_numpy(d)


@pytest.mark.parametrize("max_step", [2, 3])
def test_align_equals_plain_loop(max_step):
    g = torch.Generator().manual_seed(0)
    dist = torch.rand(40, 30, generator=g, dtype=torch.float64)
    back, ends = align(lambda lo, hi: dist[lo:hi], 40, 30, step_penalty=0.3, restart_penalty=2.0,
                       max_step=max_step)
    want_back, want_ends = plain_align(dist.numpy(), 0.3, 2.0, max_step)
    np.testing.assert_array_equal(back[1:], want_back[1:])
    np.testing.assert_array_equal(ends, want_ends)


def test_rows_are_taken_in_blocks(monkeypatch):
    import mspr_torch.matching.alignment as alignment

    dist = warped_distances(np.arange(50) * 1.3, 80, 0.5, 1)
    whole = align(lambda lo, hi: dist[lo:hi], 50, 80, step_penalty=0.3, restart_penalty=10.0, max_step=3)
    monkeypatch.setattr(alignment, "ROWS_PER_BLOCK", 7)
    asked = []

    def rows(lo, hi):
        asked.append((lo, hi))
        return dist[lo:hi]

    blocks = align(rows, 50, 80, step_penalty=0.3, restart_penalty=10.0, max_step=3)
    assert max(hi - lo for lo, hi in asked) == 7
    np.testing.assert_array_equal(whole[0], blocks[0])
    np.testing.assert_array_equal(whole[1], blocks[1])


def test_slopes_follow_a_speed_that_keeps_changing():
    # speed 0.7 <-> 1.4 over 300 frames, as bench_speed.py's smooth variant
    t = np.arange(900)
    speed = 1.05 - 0.35 * np.cos(2 * np.pi * t / 300)
    pos = np.concatenate([[10.0], 10.0 + np.cumsum(speed[:-1])])
    dist = warped_distances(pos, int(pos[-1]) + 20, 0.5, 2)
    profile = AlignmentProfile().profile_from_rows(lambda lo, hi: dist[lo:hi], *dist.shape).numpy()
    err = np.abs(profile[60:] - speed[60:])
    assert np.median(err) < 0.05 and np.quantile(err, 0.9) < 0.15
    # a line over the same 48 frames lags the changing speed (the quadratic does not)
    line = AlignmentProfile(fit_degree=1).profile_from_rows(lambda lo, hi: dist[lo:hi], *dist.shape).numpy()
    assert np.median(np.abs(line[60:] - speed[60:])) > 2 * np.median(err)


def test_a_stop_reads_as_nearly_zero_speed():
    speed = np.ones(300)
    speed[150:190] = 0.0
    pos = np.concatenate([[5.0], 5.0 + np.cumsum(speed[:-1])])
    dist = warped_distances(pos, 300, 0.3, 3)
    profile = AlignmentProfile().profile_from_rows(lambda lo, hi: dist[lo:hi], *dist.shape).numpy()
    assert np.median(profile[170:190]) < 0.15 and np.median(profile[100:145]) == pytest.approx(1.0, abs=0.05)


def test_profile_is_causal():
    dist = warped_distances(np.arange(200) * 1.2, 260, 0.5, 4)
    other = dist.clone()
    other[120:] = torch.rand(80, 260, dtype=torch.float64)
    a = AlignmentProfile().profile_from_rows(lambda lo, hi: dist[lo:hi], 200, 260)
    b = AlignmentProfile().profile_from_rows(lambda lo, hi: other[lo:hi], 200, 260)
    assert torch.equal(a[:120], b[:120]) and not torch.equal(a, b)


def test_path_slopes_of_a_straight_path():
    back = np.ones((30, 40), dtype=np.int8)
    back[0] = -1
    ends = np.arange(30)
    speed = path_slopes(back, ends, 16, 2)
    assert speed[0] == 1.0 and np.allclose(speed[8:], 1.0)


@pytest.mark.parametrize("kwargs,match", [
    ({"step_penalty": -1.0}, "step_penalty"),
    ({"restart_penalty": 0.0}, "restart_penalty"),
    ({"max_step": 1}, "max_step"),
    ({"fit_frames": 4}, "fit_frames"),
    ({"fit_degree": 3}, "fit_degree"),
    ({"min_speed": 0.0}, "min_speed"),
    ({"refine_factors": [1.05, 0.0]}, r"alignment\.refine_factors"),
])
def test_bad_settings_name_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        AlignmentProfile(**kwargs)


def test_speed_search_takes_the_alignment_settings():
    search = SpeedSearch(profile="alignment", alignment={"step_penalty": 0.5, "fit_frames": 96})
    assert search.alignment.step_penalty == 0.5 and search.alignment.fit_frames == 96
    # each profile has its own factors around it, 1 first
    assert search.alignment.refine_factors == (1.0, 0.92, 0.96, 1.04, 1.08)
    assert search.refine_factors == (1.0, 0.96, 0.98, 1.02, 1.04)
    with pytest.raises(ValueError, match="speed_search.profile"):
        SpeedSearch(profile="dp")
    with pytest.raises(TypeError, match="speed_search.alignment"):
        SpeedSearch(alignment=3)
