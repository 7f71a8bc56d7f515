"""The streaming Localiser under speed hypotheses gives the batch pipeline's answers, frame by frame.

Batch: :func:`build_inputs` without distance resampling, with the default
:class:`SpeedSearch` (the grid of 17 constant speeds, stops held where the grid's answers
place them, the 144-frame speed profile and x0.96..1.04 around it, the grid's answers
competing where the profile changes, there on the short windows only) and the default
:class:`MultiScale`. Streaming: one :meth:`Localiser.step_features` per query frame. The
query is the demo route's (driven at 0.7-1.3x the reference's speed) with a 30-frame stop
added. Measured: the answers are equal on every frame, the confidences to 5e-7; the
reported speeds agree to 1e-5 on most frames but by up to 0.04-0.06 on a few, where
float32 rounding of the costs moves the parabola that interpolates between grid speeds
(the streaming rows come from one-row products); with windows of at most 8 frames where the
speed changes, on 4 of about 330 frames by one grid step (two grid speeds giving the same
answer at the same cost, the tie broken by rounding; with ``changing_lag_frames=12`` on 3
frames by up to two). Equal answers are asserted on all
frames, so a rounding that flipped a step would show.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from mspr_torch.data.variants import speed_variant, variant_frames
from mspr_torch.matching import SequenceMatcher, SpeedSearch
from mspr_torch.methods import MultiScale, build_inputs
from mspr_torch.online import Localiser
from mspr_torch.online.localiser import _speed_search
from mspr_torch.verification import CoarseToFine
from tests.helpers import pixel_demo_parts

WARMUP = 20.0


@pytest.fixture(scope="module")
def parts():
    pair, backbone, pca, reference, query, bank = pixel_demo_parts(300)
    params = {"stop_frames": 30, "at_frame": 150}
    variant = speed_variant(pair, "stop", drop_distance=True, **params)
    query = query[torch.as_tensor(variant_frames(len(pair.query), "stop", **params))]
    return variant, backbone, pca, reference, query, bank


@pytest.mark.parametrize("short_windows, lag", [(None, None), (8, None), (8, 12)])
def test_streamed_speed_search_equals_batch(parts, short_windows, lag):
    """``short_windows``: where the profile changes, only windows of at most this many frames
    (None: the default 48, which keeps all of this hierarchy's 4, 8 and 16). ``lag``:
    ``changing_lag_frames`` (the profile lagging its recent estimates is a change too)."""
    variant, backbone, pca, reference, query, bank = parts
    matcher = SequenceMatcher()
    search = SpeedSearch(changing_lag_frames=lag)
    if short_windows is not None:
        search = SpeedSearch(changing_max_frames=short_windows, changing_lag_frames=lag)
    inputs = build_inputs(variant, reference, query, bank, matcher, torch.device("cpu"), centring="causal",
                          centring_warmup_frames=WARMUP, resample_step_m=None, speed_search=search)
    assert inputs.speed_search and inputs.stationary is not None
    match = MultiScale(verifier=CoarseToFine).run("multi_scale", inputs).results[0].match
    if short_windows is not None:  # the limit changes batch answers: the stream has something to follow
        every = replace(inputs, speed=SpeedSearch(changing_max_frames=None))
        plain = MultiScale(verifier=CoarseToFine).run("multi_scale", every).results[0].match
        assert int((plain.index != match.index).sum()) >= 5
    if lag is not None:  # so does the lag: more frames are changing
        no_lag = replace(inputs, speed=SpeedSearch(changing_max_frames=short_windows))
        other = MultiScale(verifier=CoarseToFine).run("multi_scale", no_lag).results[0].match
        assert int((other.index != match.index).sum()) >= 5  # measured 96
    loc = Localiser(backbone=backbone, pca=pca, bank=bank, reference=reference,
                    verifier=CoarseToFine(matcher=matcher), warmup_frames=WARMUP, speed_search=search)
    results = [loc.step_features(query[i]) for i in range(len(query))]
    assert sum(loc._speed.held) >= 20  # the stop is held, as in batch (speed 0 there)
    # where the profile changes (the demo query's speed does), the grid's answers compete
    assert any(loc._speed._changing(f) for f in range(len(results)))
    assert loc._speed._short == (None if short_windows is None else 2)  # 4 and 8 there
    index = torch.tensor([r.candidate for r in results])
    differ = torch.nonzero(index != match.index).flatten()
    assert differ.numel() == 0, f"answers differ at frames {differ[:10].tolist()}"
    cost = torch.tensor([r.confidence for r in results], dtype=torch.float64)
    finite = torch.isfinite(match.cost)
    assert torch.equal(torch.isfinite(cost), finite) and finite.sum() > len(results) // 2
    torch.testing.assert_close(cost[finite], match.cost[finite].double(), rtol=1e-4, atol=1e-4)
    speed = torch.tensor([np.nan if r.speed is None else r.speed for r in results], dtype=torch.float64)
    known = torch.isfinite(match.speed)
    assert torch.equal(torch.isfinite(speed), known)
    gap = (speed[known] - match.speed[known]).abs()
    assert float(gap.median()) < 1e-4
    # Where neighbouring grid speeds give the same answer at the same cost (short windows showing
    # the same frames), float32 rounding picks any of them: a gap of a grid step (x1.09), with
    # the lag gate on 3 frames also two (measured), on few frames.
    big = gap > 0.1
    assert int(big.sum()) <= 0.02 * int(known.sum())
    ratio = torch.maximum(speed[known][big] / match.speed[known][big], match.speed[known][big] / speed[known][big])
    assert bool((ratio <= 2 ** (2 / 8) * 1.001).all())
    assert bool((speed[known & (match.speed == 0)] == 0).all()) and int((match.speed == 0).sum()) >= 20
    # the speeds reported vary about the demo query's 0.7-1.3x, not pinned at 1
    lo, mid, hi = np.quantile(speed[known & (speed > 0)].numpy(), [0.05, 0.5, 0.95])
    assert 0.8 < mid < 1.25 and hi - lo > 0.15
    # a new traverse starts from nothing
    loc.reset()
    again = [loc.step_features(query[i]) for i in range(40)]
    assert [r.candidate for r in again] == [r.candidate for r in results[:40]]


def test_speed_search_choice_of_a_stream():
    cfg = OmegaConf.create({"speed_search": {"_target_": "mspr_torch.matching.SpeedSearch", "when": "auto"}})
    # auto: the reference's length stands in for the drive's (0.5 x R >= 4 x 96 from R = 768)
    assert _speed_search(cfg, None, False, 800, 96) is not None
    assert _speed_search(cfg, None, False, 700, 96) is None
    assert _speed_search(cfg, None, True, 800, 96) is None  # distance steps: resampling matches speed
    assert _speed_search(cfg, False, False, 800, 96) is None
    forced = _speed_search(OmegaConf.create({"speed_search": {**cfg.speed_search, "when": "never"}}),
                           True, False, 100, 96)
    assert forced is not None and forced.when == "always"
    assert _speed_search(OmegaConf.create({}), None, False, 800, 96) is None  # a run from before speed search
    with pytest.raises(ValueError, match="distance_steps=False"):
        _speed_search(cfg, True, True, 800, 96)


def test_streamed_speed_search_refuses_distance_steps_and_the_alignment(parts):
    variant, backbone, pca, reference, _, bank = parts
    dist = np.arange(reference.shape[0], dtype=np.float64)
    with pytest.raises(ValueError, match="not on distance steps"):
        Localiser(backbone=backbone, pca=pca, bank=bank, reference=reference, verifier=CoarseToFine(),
                  reference_distance_m=dist, step_m=1.0, speed_search=SpeedSearch())
    with pytest.raises(ValueError, match="not streamed"):
        Localiser(backbone=backbone, pca=pca, bank=bank, reference=reference, verifier=CoarseToFine(),
                  speed_search=SpeedSearch(profile="alignment"))
    with pytest.raises(ValueError, match="smoothing_frames=5 is not streamed"):
        Localiser(backbone=backbone, pca=pca, bank=bank, reference=reference, verifier=CoarseToFine(),
                  speed_search=SpeedSearch(smoothing_frames=5))


@pytest.mark.parametrize("speed", [0.6, 1.0, 1.7])
def test_running_window_sums_equal_the_windows_summed_anew(speed):
    """A hypothesis's window sums kept step by step (one row in, one out) are the diagonal sums
    of the rows its window shows, at every step; a hypothesis left behind for more than a window
    sums anew, and one whose rows have left the history gets None."""
    from mspr_torch.matching.single_scale import diagonal_sums
    from mspr_torch.online.speed import PseudoDistance, StreamingSpeedSearch, _Hypothesis

    g = torch.Generator().manual_seed(3)
    hist, n_ref, size = 64, 40, 6
    rows = torch.rand(2, hist, n_ref, generator=g)  # frame f at row f % hist
    stream = StreamingSpeedSearch(SpeedSearch(stationary_ratio=0), CoarseToFine(), [size, 12],
                                  torch.rand(n_ref, 3, generator=g), hist)
    hyp = _Hypothesis(PseudoDistance(), lambda f: speed)
    checked = 0
    for f in range(120):
        hyp.distance.append(f * speed)
        k = hyp.distance.step_of(f)
        if k < size - 1 or f in range(50, 60):  # frames 50..59: not verified (left behind)
            continue
        got = stream._window_sums(hyp, size, k, rows.double(), f)  # the float64 rows it keeps
        shown = hyp.distance.shown(k - size + 1, k)
        if f - int(shown[0]) >= hist:
            assert got is None
            continue
        want = diagonal_sums(rows[:, torch.as_tensor(shown % hist)].double())
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        checked += 1
    assert checked > 80
    old = _Hypothesis(PseudoDistance(), lambda f: 1.0)
    for f in range(hist + size):
        old.distance.append(float(f))
    assert stream._window_sums(old, size, size - 1, rows.double(), hist + size) is None  # its rows are gone
