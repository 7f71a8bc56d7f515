"""Stops: stationary frames found from the features; which query stops speed search holds."""

from __future__ import annotations

import pytest
import torch

from mspr_torch.matching.stationary import stationary_frames, stop_starts, stops_to_hold


def _stationary_loop(x: torch.Tensor, ratio: float, window: int) -> list[bool]:
    """Plain reference: the median of the moving frames' distances, recomputed per frame."""
    flags, moving = [False], []
    for t in range(1, x.shape[0]):
        d = float(((x[t].double() - x[t - 1].double()) ** 2).sum())
        hist = moving[-window:]
        still = d == 0.0 or (len(hist) > 0 and d <= ratio * float(torch.tensor(hist, dtype=torch.float64).median()))
        if not still:
            moving.append(d)
        flags.append(still)
    return flags


def test_stationary_frames_finds_a_noisy_stop_and_equals_a_plain_loop():
    g = torch.Generator().manual_seed(0)
    walk = torch.randn(60, 8, generator=g).cumsum(0)
    frames = list(range(20)) + [19] * 10 + list(range(20, 60))  # 10 extra frames of place 19
    x = walk[frames] + 1e-3 * torch.randn(len(frames), 8, generator=g)  # a still camera's noise
    still = stationary_frames(x, ratio=0.05, window=16)
    assert still.dtype == torch.bool and still.shape == (70,)
    assert still[20:30].all() and not still[:20].any() and not still[30:].any()
    assert still.tolist() == _stationary_loop(x, 0.05, 16)
    # the median comes from moving frames only: a stop longer than the window is found whole
    long_stop = walk[list(range(10)) + [9] * 40 + list(range(10, 30))]
    assert stationary_frames(long_stop, ratio=0.05, window=8)[10:50].all()
    # causal: a frame's flag does not change when later frames do
    y = x.clone()
    y[40:] = torch.randn(30, 8, generator=g)
    assert stationary_frames(y, 0.05, 16)[:40].tolist() == still[:40].tolist()
    for bad, match in (((x, -1.0), "ratio"), ((x, 0.1, 0), "window"), ((x[0], 0.1), "features")):
        with pytest.raises(ValueError, match=match):
            stationary_frames(*bad)


def test_stop_starts():
    still = torch.tensor([False, True, True, False, False, True, False, True])
    assert stop_starts(still) == [(1, 2), (5, 1), (7, 1)]
    assert stop_starts(torch.zeros(4, dtype=torch.bool)) == []


def test_a_stop_is_held_only_where_the_reference_keeps_moving():
    q_still = torch.zeros(100, dtype=torch.bool)
    q_still[20:30] = True  # the query stands at the place it reached at frame 19
    q_still[60:70] = True  # and again after frame 59
    r_still = torch.zeros(120, dtype=torch.bool)
    r_still[65:75] = True  # the reference stood still near where the second stop is
    answers = torch.arange(100)  # answered frame for frame
    hold = stops_to_hold(q_still, r_still, answers)
    # held from the second stationary frame on (the first is one slow frame)
    assert hold[21:30].all() and not hold[60:70].any() and int(hold.sum()) == 9
    # a reference stop beyond the margin does not count; an unanswered place is not held
    assert stops_to_hold(q_still, r_still, answers, margin=2)[61:70].all()
    unanswered = answers.clone()
    unanswered[10:20] = -1
    assert not stops_to_hold(q_still, r_still, unanswered)[20:30].any()
    # one of the answers before the stop near a reference stop is enough not to hold it
    once = answers.clone()
    once[15] = 70
    assert not stops_to_hold(q_still, r_still, once)[20:30].any()
    assert stops_to_hold(q_still, r_still, once, lookback=4)[21:30].all()
    # single repeated frames (a slow query) are not stops
    slow = torch.zeros(100, dtype=torch.bool)
    slow[3::4] = True
    assert not stops_to_hold(slow, r_still, answers).any()
    with pytest.raises(ValueError, match="shape"):
        stops_to_hold(q_still, r_still, answers[:50])
