"""Multi-scale matching of a query driven at another speed, without odometry.

A frame-aligned pair of feature traverses (a smooth random walk: neighbouring frames
look alike, as on a real route, plus per-frame noise) is turned into speed variants by
dropping or repeating query frames (mspr_torch.data.variants), with the ground truth
carried along. Floors measured on this seed (AUC of multi_scale, speed search off ->
on, the default 144-frame profile): equal speed 0.994 -> 0.994, 0.75x 0.744 -> 0.993,
1.33x 0.518 -> 0.917, 1.5x 0.161 -> 0.992, a 20-frame stop 0.972 -> 0.993 (held, the
default); with a 48-frame profile 1.33x gave 0.885 and 1.5x 0.912. The asserts leave
about 0.04 below those figures for other BLAS roundings; the equal-speed cost must stay
within 0.01.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mspr_torch.data.ground_truth import frame_tolerance_mask
from mspr_torch.data.route import Route, RoutePair
from mspr_torch.data.variants import speed_variant, variant_frames
from mspr_torch.eval.metrics import evaluate_match
from mspr_torch.heads import HeadBank
from mspr_torch.matching import SequenceMatcher, SpeedSearch
from mspr_torch.methods import MultiScale, SingleScales, build_inputs
from mspr_torch.scales import Scale
from mspr_torch.verification import CoarseToFine

N, DIM = 900, 8
SIZES = (6, 12, 24)


@pytest.fixture(scope="module")
def traverses():
    g = torch.Generator().manual_seed(4)
    walk = torch.randn(N, DIM, generator=g).cumsum(0) * 0.3  # places change slowly
    walk += torch.randn(N, DIM, generator=g)  # and each frame has its own detail
    ref = walk + 0.4 * torch.randn(N, DIM, generator=g)
    qry = walk + 0.4 * torch.randn(N, DIM, generator=g)
    frames = np.zeros((N, 1, 1, 3), dtype=np.uint8)
    pair = RoutePair("walk", Route("ref", frames), Route("qry", frames), frame_tolerance_mask(N, N, 2),
                     {"frames": 2})
    return pair, ref, qry


def run(pair, ref, qry, speed_search):
    bank = HeadBank([Scale(size=s, offsets=1) for s in SIZES], in_dim=DIM)
    inputs = build_inputs(pair, ref, qry, bank, SequenceMatcher(), torch.device("cpu"),
                          centring="none", speed_search=speed_search)
    ms = MultiScale(verifier=CoarseToFine).run("multi_scale", inputs).results[0]
    singles = SingleScales().run("single_scale", inputs).results
    best_single = max((evaluate_match(r.match, pair.ground_truth) for r in singles if r.name != "single_scale"),
                      key=lambda m: m.auc)
    return evaluate_match(ms.match, pair.ground_truth), best_single, ms.match


@pytest.mark.parametrize("kind,params,floor", [
    ("constant", {"speed": 0.75}, 0.95), ("constant", {"speed": 4 / 3}, 0.85),
    ("constant", {"speed": 1.5}, 0.85), ("stop", {"stop_frames": 20}, 0.93),
])
def test_speed_variants(traverses, kind, params, floor):
    pair, ref, qry = traverses
    variant = speed_variant(pair, kind, drop_distance=True, **params)
    at = torch.as_tensor(variant_frames(N, kind, **params))
    off, _, _ = run(variant, ref, qry[at], SpeedSearch(when="never"))
    on, _, match = run(variant, ref, qry[at], SpeedSearch())
    assert on.auc >= floor and on.auc >= off.auc - 0.01
    if kind == "constant":
        assert on.auc >= off.auc + 0.1  # the equal-speed matcher misses these
        answered = torch.isfinite(match.speed)
        assert float(match.speed[answered].median()) == pytest.approx(params["speed"], rel=0.03)


def test_equal_speed_cost_is_small(traverses):
    pair, ref, qry = traverses
    on, _, match = run(pair, ref, qry, SpeedSearch())
    off, _, _ = run(pair, ref, qry, SpeedSearch(when="never"))
    assert on.auc >= off.auc - 0.01 and on.recall_at_100p >= off.recall_at_100p - 0.01
    assert float(match.speed[torch.isfinite(match.speed)].median()) == pytest.approx(1.0, abs=0.01)


def test_short_routes_stay_at_equal_speed(traverses):
    """auto: too few frames for the slowest hypothesis to hold the longest window 4 times."""
    pair, ref, qry = traverses
    short = speed_variant(pair, "constant", drop_distance=True, speed=1.0)
    bank = HeadBank([Scale(size=s, offsets=1) for s in SIZES], in_dim=DIM)
    n = 191  # 0.5 x 191 < 4 x 24
    sub = RoutePair("walk", Route("ref", short.reference.frames[:n]), Route("qry", short.query.frames[:n]),
                    short.ground_truth[:n, :n], {"frames": 2})
    inputs = build_inputs(sub, ref[:n], qry[:n], bank, SequenceMatcher(), torch.device("cpu"),
                          speed_search=SpeedSearch())
    assert not inputs.speed_search and inputs.speeds == (1.0,)
    forced = build_inputs(sub, ref[:n], qry[:n], bank, SequenceMatcher(), torch.device("cpu"),
                          speed_search=SpeedSearch(when="always"))
    assert forced.speed_search and len(forced.speeds) == 17


def test_alignment_profile_follows_a_smooth_speed_profile(traverses):
    # Measured on this seed (R@100P / AUC of multi_scale): grid 0.061 / 0.932, alignment
    # 0.874 / 0.984, both 0.781 / 0.991; the best single scale with the grid 0.764 / 0.987.
    # Constant hypotheses fit no 24-frame window of a speed that keeps changing; the
    # alignment's profile does.
    pair, ref, qry = traverses
    params = {"speed_lo": 0.7, "speed_hi": 1.4, "period_frames": 300}
    variant = speed_variant(pair, "smooth", drop_distance=True, **params)
    at = torch.as_tensor(variant_frames(N, "smooth", **params))
    grid, _, _ = run(variant, ref, qry[at], SpeedSearch(profile="grid"))
    both, best_single, match = run(variant, ref, qry[at], SpeedSearch(profile="both"))
    assert both.recall_at_100p >= 0.7 and both.auc >= 0.97
    assert both.recall_at_100p >= grid.recall_at_100p + 0.5
    assert both.auc >= best_single.auc - 0.01
    # the reported speeds span the profile's range
    answered = torch.isfinite(match.speed)
    lo, hi = np.quantile(match.speed[answered].numpy(), [0.05, 0.95])
    assert lo < 0.8 and hi > 1.25


def test_shared_distances_give_the_answers_of_per_hypothesis_distances(traverses):
    # one distance matrix per head for all hypotheses, or each hypothesis its own rows
    pair, ref, qry = traverses
    variant = speed_variant(pair, "constant", drop_distance=True, speed=4 / 3)
    at = torch.as_tensor(variant_frames(N, "constant", speed=4 / 3))
    shared, _, m_shared = run(variant, ref, qry[at], SpeedSearch(shared_distances_gb=2.0))
    own, _, m_own = run(variant, ref, qry[at], SpeedSearch(shared_distances_gb=0))
    assert torch.equal(m_shared.index, m_own.index)
    assert torch.allclose(m_shared.cost, m_own.cost, rtol=1e-4, atol=1e-4)
    assert shared.auc == pytest.approx(own.auc, abs=1e-6)


def test_a_stop_of_the_query_alone_is_held(traverses):
    """A 60-frame stop in the query only (a still camera's noise on the repeats), and one at
    the same place in both traverses.

    Measured on this seed (AUC / R@100P): query stop, not held 0.927 / 0.709, held 0.994 /
    0.994. The shared stop is not held (the reference stands still there too), so its answers
    stay those of frame-by-frame matching (0.989 / 0.737: inside a shared stop every frame
    looks alike, and the ground truth pairs them frame for frame).
    """
    pair, ref, qry = traverses
    search = SpeedSearch(profile_frames=48, count=17, stationary_ratio=0.0)
    held = SpeedSearch(profile_frames=48, count=17)  # the default holds stops
    params = {"stop_frames": 60, "at_frame": 450}
    variant = speed_variant(pair, "stop", drop_distance=True, **params)
    at = torch.as_tensor(variant_frames(N, "stop", **params))
    noisy = qry[at] + 1e-3 * torch.randn(at.numel(), DIM, generator=torch.Generator().manual_seed(1))
    kept, _, _ = run(variant, ref, noisy, search)
    held_still, _, match = run(variant, ref, noisy, held)
    assert held_still.auc >= 0.98 and held_still.auc >= kept.auc + 0.03
    assert held_still.recall_at_100p >= 0.95 and held_still.recall_at_100p >= kept.recall_at_100p + 0.2
    stop = slice(451, 511)  # the repeats of frame 450: answered where the vehicle stands
    assert (match.index[stop] - 450).abs().max() <= 2
    assert bool((match.speed[452:511] == 0).all())  # held from the second repeat on, at speed 0
    # both traverses stand still at the same place for 30 frames, frame for frame: not held
    shared = torch.as_tensor(variant_frames(N, "stop", stop_frames=30, at_frame=450))[:N]
    still_ref = ref[shared] + 1e-3 * torch.randn(N, DIM, generator=torch.Generator().manual_seed(2))
    still_qry = qry[shared] + 1e-3 * torch.randn(N, DIM, generator=torch.Generator().manual_seed(3))
    _, _, off = run(pair, still_ref, still_qry, search)
    _, _, on = run(pair, still_ref, still_qry, held)
    assert torch.equal(on.index, off.index) and torch.equal(on.cost, off.cost)


def test_grid_answers_compete_with_the_profile(traverses):
    """keep_grid: each frame keeps the more confident of its best grid answer and the profile's.

    Measured on this seed (R@100P / AUC; grid alone, profile (the default), keep_grid):
    equal speed 0.417 / 0.972, 0.993 / 0.993, 0.438 / 0.977; 1.33x 0.116 / 0.801,
    0.036 / 0.917, 0.049 / 0.813. On this walk the grid's slow hypotheses give confident
    near misses (speed 0.55 at equal speed, 9 frames short), which is why it is off by default.
    """
    pair, ref, qry = traverses
    variant = speed_variant(pair, "constant", drop_distance=True, speed=4 / 3)
    qv = qry[torch.as_tensor(variant_frames(N, "constant", speed=4 / 3))]
    _, _, grid = run(variant, ref, qv, SpeedSearch(profile_frames=0))
    _, _, profile = run(variant, ref, qv, SpeedSearch())
    both_metrics, _, both = run(variant, ref, qv, SpeedSearch(keep_grid=True))
    from_grid = grid.cost < profile.cost  # ties go to the profile
    assert bool(from_grid.any()) and bool((~from_grid).any())
    assert torch.equal(both.index, torch.where(from_grid, grid.index, profile.index))
    assert torch.equal(both.cost, torch.minimum(grid.cost, profile.cost))
    expected_speed = torch.where(from_grid, grid.speed, profile.speed)
    assert torch.equal(both.speed.nan_to_num(-1.0), expected_speed.nan_to_num(-1.0))
    assert both_metrics.auc >= 0.78
    with pytest.raises(ValueError, match="keep_grid"):
        SpeedSearch(keep_grid="yes")


def test_svm_arrays_read_the_query_under_the_speed_hypotheses(traverses):
    """svm_multi_scale with speed_search: the stages the other multi-scale methods run.

    Measured on this walk at 1.5x (R@100P / AUC): at equal speed only 0.000 / 0.324, with
    the speed hypotheses 0.000 / 0.567, reported speed 1.517 (median). The arrays are weak
    on this 8-d walk whatever the speed (0.000 / 0.655 frame-aligned), so only AUC and the
    speed are asserted.
    """
    from mspr_torch.methods import SVMArrays
    from mspr_torch.svm import SVMSettings

    pair, ref, qry = traverses
    variant = speed_variant(pair, "constant", drop_distance=True, speed=1.5)
    qv = qry[torch.as_tensor(variant_frames(N, "constant", speed=1.5))]
    bank = HeadBank([Scale(size=s, offsets=1) for s in SIZES], in_dim=DIM)
    inputs = build_inputs(variant, ref, qv, bank, SequenceMatcher(), torch.device("cpu"),
                          centring="none", speed_search=SpeedSearch())
    assert inputs.speed_search
    searched = SVMArrays(settings=SVMSettings(), speed_search=True)
    plain = SVMArrays(settings=SVMSettings())  # the default: equal speed only
    on = searched.run("svm", inputs).results
    off = plain.run("svm", inputs).results
    on_m, off_m = (evaluate_match(r[0].match, variant.ground_truth) for r in (on, off))
    assert on_m.auc >= off_m.auc + 0.15
    speed = on[0].match.speed
    assert float(speed[torch.isfinite(speed)].median()) == pytest.approx(1.5, rel=0.03)
    assert on[0].extra["speed_hypotheses"] >= 17 and "speed_hypotheses" not in off[0].extra
    # off: the arrays read the query one for one, as without speed search at all
    never = build_inputs(variant, ref, qv, bank, SequenceMatcher(), torch.device("cpu"),
                         centring="none", speed_search=SpeedSearch(when="never"))
    alone = plain.run("svm", never).results
    for a, b in zip(off, alone):
        assert torch.equal(a.match.index, b.match.index) and torch.equal(a.match.cost, b.match.cost)
    answered = off[0].match.index >= 0
    assert bool((off[0].match.speed[answered] == 1.0).all())
    # the results with fewer scales choose among the same hypotheses
    assert [r.name for r in on] == [r.name for r in off] == ["svm", "svm_k2"]
    assert float(on[1].match.speed[torch.isfinite(on[1].match.speed)].median()) == pytest.approx(1.5, rel=0.05)
    with pytest.raises(ValueError, match="speed_search"):
        SVMArrays(settings=SVMSettings(), speed_search="yes")


def test_speed_changing_is_the_windowed_range():
    from mspr_torch.matching import speed_changing

    g = torch.Generator().manual_seed(3)
    profile = torch.exp(0.2 * torch.randn(300, generator=g, dtype=torch.float64).cumsum(0) / 10)
    for ratio, window, settle in [(1.15, 150, 143), (1.05, 20, 0), (1.3, 1, 10)]:
        got = speed_changing(profile, ratio, window, settle=settle)
        want = torch.zeros(300, dtype=torch.bool)
        for t in range(settle, 300):
            recent = profile[max(settle, t - window + 1) : t + 1]
            want[t] = bool(recent.max() > ratio * recent.min())
        assert torch.equal(got, want)
    assert not bool(speed_changing(profile, 1.15, 150, settle=400).any())
    # the recent speed departing from the profile by more than the ratio (either way) is a change too
    recent = profile * torch.exp(0.1 * torch.randn(300, generator=g, dtype=torch.float64))
    recent[200] = float("nan")  # no recent estimate: no departure
    got = speed_changing(profile, 1.1, 150, settle=143, recent=recent)
    range_only = speed_changing(profile, 1.1, 150, settle=143)
    departs = torch.maximum(recent / profile, profile / recent) > 1.1
    departs[:143] = False
    assert torch.equal(got, range_only | departs)
    assert bool((got & ~range_only).any()) and bool(got[200]) == bool(range_only[200])
    with pytest.raises(ValueError, match="recent"):
        speed_changing(profile, 1.1, 150, recent=recent[:10])
    with pytest.raises(ValueError, match="changing_ratio"):
        SpeedSearch(changing_ratio=0.9)
    with pytest.raises(ValueError, match="changing_lag_frames"):
        SpeedSearch(changing_lag_frames=0)


def test_the_grid_competes_where_the_speed_changes(traverses):
    """changing_ratio (default 1.15 over 150 frames, after the profile's median has filled).

    Measured on this seed (R@100P / AUC of multi_scale, along the running median alone ->
    the default): smooth 0.7-1.4x 0.072 / 0.644 -> 0.072 / 0.890; at constant speeds and
    the stop the profile never changes by 15 % after it has settled, so nothing changes
    (1.5x 0.992 / 0.992 both ways; it does within the first 150 frames, where the median
    converges, and letting the grid compete there cost 1.5x 0.74 R@100P).
    """
    pair, ref, qry = traverses
    params = {"speed_lo": 0.7, "speed_hi": 1.4, "period_frames": 300}
    variant = speed_variant(pair, "smooth", drop_distance=True, **params)
    at = torch.as_tensor(variant_frames(N, "smooth", **params))
    median_only, _, _ = run(variant, ref, qry[at], SpeedSearch(changing_ratio=None))
    gated, _, _ = run(variant, ref, qry[at], SpeedSearch())
    assert gated.auc >= 0.85 and gated.auc >= median_only.auc + 0.2
    variant = speed_variant(pair, "constant", drop_distance=True, speed=1.5)
    qv = qry[torch.as_tensor(variant_frames(N, "constant", speed=1.5))]
    _, _, plain = run(variant, ref, qv, SpeedSearch(changing_ratio=None))
    _, _, default = run(variant, ref, qv, SpeedSearch())
    assert torch.equal(plain.index, default.index) and torch.equal(plain.cost, default.cost)


def test_where_the_speed_changes_the_grid_is_not_verified_twice(traverses, monkeypatch):
    """The grid's answers with the short windows come from its one verification
    (``CoarseToFine(alternative_limit=...)``), equal to verifying the grid again with the cap."""
    import mspr_torch.methods.multi_scale as multi_scale
    from mspr_torch.methods import speed_stages

    pair, ref, qry = traverses
    params = {"speed_lo": 0.7, "speed_hi": 1.4, "period_frames": 300}
    variant = speed_variant(pair, "smooth", drop_distance=True, **params)
    qv = qry[torch.as_tensor(variant_frames(N, "smooth", **params))]
    calls = []
    forward = CoarseToFine.forward

    def counted(self, *args, **kwargs):
        calls.append(kwargs.get("scale_limit") is not None)
        return forward(self, *args, **kwargs)

    monkeypatch.setattr(CoarseToFine, "forward", counted)
    search = SpeedSearch(changing_max_frames=12)  # where the speed changes: windows 6 and 12 only
    _, _, once = run(variant, ref, qv, search)
    n_once, calls[:] = len(calls), []

    def verify_again(*args, **kwargs):
        kwargs.pop("relimit")
        return speed_stages.search_speeds(*args, **kwargs)

    monkeypatch.setattr(multi_scale, "search_speeds", verify_again)
    _, _, twice = run(variant, ref, qv, search)
    n_grid = len(search.speeds)
    assert sum(calls) == n_grid + len(search.refine_factors)  # the gate fired: the grid was capped
    assert n_once == len(calls) - n_grid
    assert torch.equal(once.index, twice.index)
    torch.testing.assert_close(once.cost, twice.cost, rtol=1e-5, atol=1e-5)
    answered = ~once.speed.isnan()
    assert torch.equal(answered, ~twice.speed.isnan())
    # sums over other chunks of windows round otherwise: near ties between hypotheses with the
    # same answer may then pick another one's speed (3 of 843 frames here)
    same_speed = (once.speed[answered] - twice.speed[answered]).abs() < 1e-9
    assert float(same_speed.double().mean()) > 0.99
