"""Speed hypotheses: the grid, resampling per hypothesis, per-frame choice, fair hierarchies."""

from __future__ import annotations

import math

import pytest
import torch

from mspr_torch.match import Match
from mspr_torch.matching import (
    SpeedSearch,
    best_per_frame,
    common_scale_counts,
    interpolated_speed,
    query_steps,
    query_steps_along,
    speed_profile,
    steps_to_frames,
)
from mspr_torch.matching.single_scale import anchor_offset


def test_grid_is_geometric_with_equal_speed_first():
    speeds = SpeedSearch(min_speed=0.5, max_speed=2.0, count=9).speeds
    assert speeds[0] == 1.0 and len(speeds) == 9
    rest = speeds[1:]
    assert rest == tuple(sorted(rest)) and rest[0] == pytest.approx(0.5) and rest[-1] == pytest.approx(2.0)
    ratios = [b / a for a, b in zip(sorted(speeds), sorted(speeds)[1:])]
    assert ratios == pytest.approx([2 ** 0.25] * 8)
    # a grid that misses 1.0 gets it added; a range without 1.0 does not
    assert SpeedSearch(min_speed=0.5, max_speed=2.0, count=4).speeds[0] == 1.0
    assert len(SpeedSearch(min_speed=0.5, max_speed=2.0, count=4).speeds) == 5
    assert 1.0 not in SpeedSearch(min_speed=1.2, max_speed=1.5, count=3).speeds


@pytest.mark.parametrize("kwargs,match", [
    ({"min_speed": 0.0}, "positive"), ({"max_speed": -1.0}, "positive"),
    ({"min_speed": 2.0, "max_speed": 1.0}, "above"), ({"count": 0}, "count"),
    ({"count": 3, "min_speed": 1.0, "max_speed": 1.0}, "min_speed < max_speed"),
    ({"when": "sometimes"}, "when"), ({"smoothing_frames": 0}, "smoothing_frames"),
    ({"min_speed": math.inf}, "positive"),
    ({"stationary_ratio": -0.1}, "stationary_ratio"), ({"stationary_ratio": math.nan}, "stationary_ratio"),
    ({"stationary_window": 0}, "stationary_window"),
    ({"refine_factors": [0.98, -1.0]}, r"speed_search\.refine_factors must be positive"),
    ({"refine_factors": 0.98}, r"speed_search\.refine_factors must be a list"),
    ({"refine_factors": ["fast"]}, r"speed_search\.refine_factors must be a list"),
])
def test_bad_settings_name_the_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SpeedSearch(**kwargs)


def test_active_and_fit_checks():
    s = SpeedSearch()
    assert s.active(distance_resampled=False) and not s.active(distance_resampled=True)
    assert SpeedSearch(when="always").active(True) and not SpeedSearch(when="never").active(False)
    # auto needs the slowest hypothesis to hold the longest window min_windows times
    assert s.active(False, n_query=768, longest_window=96) and not s.active(False, n_query=767, longest_window=96)
    assert SpeedSearch(when="always").active(False, n_query=111, longest_window=96)
    assert SpeedSearch(min_windows=0.5).active(False, n_query=111, longest_window=96)
    with pytest.raises(ValueError, match="min_windows"):
        SpeedSearch(min_windows=-1)
    assert s.check_fits(400, [6, 12, 96]) == []
    too_slow = s.check_fits(150, [6, 96])  # 0.5 x 150 = 75 steps < 96
    assert 0.5 in too_slow and 1.0 not in too_slow
    with pytest.raises(ValueError, match="min_speed=0.5.*shortest window"):
        s.check_fits(20, [12, 24])


def test_query_steps_repeat_and_drop_frames():
    # 4/3: the query skipped every 4th reference frame, so its frames are shown again
    # (step k shows the first frame that reaches it: frame 3, at 4.0, is the first past 3)
    assert query_steps(7, 4 / 3).frames.tolist() == [0, 1, 2, 3, 3, 4, 5, 6, 6]
    # 3/4: the query repeated every 3rd reference frame, so steps skip frames
    assert query_steps(9, 0.75).frames.tolist() == [0, 2, 3, 4, 6, 7, 8]  # step k: frame ceil(k / 0.75)
    assert query_steps(5, 1.0).frames.tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="speed"):
        query_steps(5, 0.0)


def test_steps_to_frames_carries_the_speed():
    steps = query_steps(4, 2.0)  # 7 steps, frame f at step 2f
    m = Match(torch.arange(7), torch.arange(7).double(), None, torch.ones(7, dtype=torch.float64))
    out = steps_to_frames(m, steps, 2.0)
    assert out.index.tolist() == [0, 2, 4, 6] and out.cost.tolist() == [0, 2, 4, 6]
    assert out.speed.tolist() == [2.0] * 4


def plain_choice(costs, window):
    """Loop reference: per frame, the hypothesis with the lowest mean of its finite
    costs over the last `window` frames, among those answering the frame."""
    n_v, n_q = len(costs), len(costs[0])
    pick = []
    for f in range(n_q):
        best, arg = math.inf, 0
        for v in range(n_v):
            if not math.isfinite(costs[v][f]):
                continue
            vals = [c for c in costs[v][max(0, f - window + 1): f + 1] if math.isfinite(c)]
            score = sum(vals) / len(vals)
            if score < best:
                best, arg = score, v
        pick.append(arg)
    return pick


@pytest.mark.parametrize("window", [1, 3, 8])
def test_best_per_frame_equals_loop(window):
    g = torch.Generator().manual_seed(0)
    n_v, n_q = 4, 30
    cost = torch.randn(n_v, n_q, generator=g, dtype=torch.float64)
    cost[torch.rand(n_v, n_q, generator=g) < 0.2] = math.inf
    matches = [Match(torch.where(torch.isfinite(c), torch.arange(n_q) + v, -1), c, None,
                     torch.full((n_q,), 0.5 + v, dtype=torch.float64)) for v, c in enumerate(cost)]
    out, win = best_per_frame(matches, window)
    want = plain_choice(cost.tolist(), window)
    assert win.tolist() == want
    for f, v in enumerate(want):
        assert int(out.index[f]) == int(matches[v].index[f])
        assert float(out.cost[f]) == float(cost[v, f]) or not math.isfinite(cost[v, f])
        assert float(out.speed[f]) == 0.5 + v


def test_best_per_frame_of_one_is_that_match():
    m = Match(torch.tensor([3, -1, 2]), torch.tensor([0.5, math.inf, 0.1]), torch.tensor([[3, 1], [-1, -1], [2, 0]]))
    out, win = best_per_frame([m])
    assert torch.equal(out.index, m.index) and torch.equal(out.cost, m.cost) and torch.equal(out.ranked, m.ranked)
    assert win.tolist() == [0, 0, 0]


@pytest.mark.parametrize("anchor", ["end", "center"])
def test_common_scale_counts_equals_loop(anchor):
    n_q, sizes, speeds = 40, [3, 6, 12], [1.0, 0.6, 1.7]
    steps = [None if v == 1.0 else query_steps(n_q, v) for v in speeds]
    got = common_scale_counts(steps, n_q, sizes, anchor)
    for f in range(n_q):
        counts = []
        for st in steps:
            j = f if st is None else int(st.step_of_frame[f])
            n = n_q if st is None else st.frames.numel()
            counts.append(sum(0 <= j - anchor_offset(s, anchor) and j - anchor_offset(s, anchor) + s <= n
                              for s in sizes))
        assert int(got[f]) == min(counts), f"frame {f}"


def test_speed_profile_is_a_causal_median_of_log_speed():
    nan = float("nan")
    speed = torch.tensor([nan, nan, 1.0, 4.0, 0.25, 1.0, 2.0, nan, 2.0], dtype=torch.float64)
    got = speed_profile(speed, 3)
    # frames before the first estimate take it; then the (lower) median of the last 3
    # finite log speeds: one outlier (4.0, 0.25) never moves it
    want = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0]
    assert got.tolist() == pytest.approx(want)
    assert speed_profile(torch.full((4,), nan), 5).tolist() == [1.0] * 4
    with pytest.raises(ValueError, match="window"):
        speed_profile(speed, 0)


def test_query_steps_along_a_constant_profile_equals_the_constant_hypothesis():
    for v in (0.75, 4 / 3):
        along = query_steps_along(torch.full((30,), v, dtype=torch.float64)).frames
        const = query_steps(30, v).frames
        # the same steps, up to the rounding of exact ties (a summed vs a multiplied position)
        assert along.shape == const.shape and int((along - const).abs().max()) <= 1
        assert int((along != const).sum()) <= 2
    # a stop: the profile keeps the frames of a slow stretch close together
    prof = torch.tensor([1.0] * 5 + [0.5] * 4 + [1.0] * 5, dtype=torch.float64)
    frames = query_steps_along(prof).frames.tolist()
    assert frames[:5] == [0, 1, 2, 3, 4] and frames[-1] == 13 and len(frames) == 12
    with pytest.raises(ValueError, match="positive"):
        query_steps_along(torch.tensor([1.0, 0.0]))


def test_speed_profile_leaves_skipped_frames_out():
    speed = torch.tensor([1.0, 1.0, 1.0, 9.0, 9.0, 9.0, 2.0, 2.0], dtype=torch.float64)
    skip = torch.tensor([False, False, False, True, True, True, False, False])
    out = speed_profile(speed, 3, skip=skip)
    # the same as the profile of the kept frames, each skipped frame taking the previous value
    kept = speed_profile(speed[~skip], 3)
    assert out.tolist() == pytest.approx([*kept[:3].tolist(), kept[2].item(), kept[2].item(), kept[2].item(),
                                          *kept[3:].tolist()])
    assert float(out.max()) < 9.0  # the skipped frames' estimates never enter the medians
    assert speed_profile(speed, 3, skip=torch.ones(8, dtype=torch.bool)).tolist() == [1.0] * 8
    with pytest.raises(ValueError, match="skip"):
        speed_profile(speed, 3, skip=skip[:4])


def test_query_steps_along_holds_still_on_held_frames():
    speed = torch.full((12,), 1.0, dtype=torch.float64)
    hold = torch.zeros(12, dtype=torch.bool)
    hold[5:8] = True  # frames 5, 6, 7 stand where frame 4 stood
    steps = query_steps_along(speed, hold)
    assert steps.step_of_frame.tolist() == [0, 1, 2, 3, 4, 4, 4, 4, 5, 6, 7, 8]
    assert steps.frames.tolist() == [0, 1, 2, 3, 4, 8, 9, 10, 11]
    # at another speed, the held frames still add nothing
    slow = query_steps_along(speed * 0.5, hold)
    assert slow.step_of_frame[4:8].unique().numel() == 1
    assert query_steps_along(speed, torch.zeros(12, dtype=torch.bool)).frames.tolist() == list(range(12))
    with pytest.raises(ValueError, match="hold"):
        query_steps_along(speed, hold[:5])


def test_interpolated_speed_finds_the_vertex_between_grid_points():
    speeds = list(SpeedSearch().speeds)
    true = torch.tensor([4 / 3, 0.75, 1.0, 0.5, 1.9], dtype=torch.float64)  # last two: near the ends
    x = torch.log(torch.tensor(speeds, dtype=torch.float64))
    matches = []
    for xv in x:
        cost = (xv - torch.log(true.double())) ** 2  # a parabola in log speed per frame
        matches.append(Match(torch.zeros(5, dtype=torch.long), cost))
    got = interpolated_speed(matches, speeds)
    assert got[:3].tolist() == pytest.approx([4 / 3, 0.75, 1.0], rel=1e-9)
    assert float(got[3]) == pytest.approx(0.5)  # at the end of the grid: the grid speed
    assert 1.68 < float(got[4]) <= 2.0
    unanswered = [Match(torch.full((5,), -1), torch.full((5,), math.inf)) for _ in speeds]
    assert torch.isnan(interpolated_speed(unanswered, speeds)).all()


def test_speed_resampling_never_shows_a_frame_before_it_is_seen():
    # each frame is answered at a step whose window ends on a frame no later than it
    g = torch.Generator().manual_seed(5)
    profiles = [torch.full((300,), v) for v in SpeedSearch(count=17).speeds]
    profiles.append(0.3 + 2.0 * torch.rand(300, generator=g, dtype=torch.float64))
    for i, profile in enumerate(profiles):
        steps = query_steps(300, float(profile[0])) if i < len(profiles) - 1 else query_steps_along(profile)
        frames = torch.arange(300)
        shown = steps.frames[steps.step_of_frame]  # the newest frame of each frame's window
        assert bool((shown <= frames).all()), f"profile {i} looks ahead"
        assert bool((steps.frames[1:] >= steps.frames[:-1]).all())
