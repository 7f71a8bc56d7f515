"""Causality of the default pipeline: no answer at or before frame t depends on a later frame.

A robot has not driven past frame t yet. The query is a smooth random walk of features
(neighbouring frames look alike, as on a real route); its frames after t are replaced
by other frames, and every method's answers and confidences at frames 0..t must stay
bit for bit the same: with causal centring (the default), with speed search (the
default without distance) and with distance resampling (the default with odometry).
Offline centring, the whole-traverse mean, must fail the same check: the test can fail.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mspr_torch.data.ground_truth import frame_tolerance_mask
from mspr_torch.data.route import Route, RoutePair
from mspr_torch.heads import HeadBank
from mspr_torch.matching import SequenceMatcher, SpeedSearch
from mspr_torch.methods import MultiScale, SingleScales, build_inputs
from mspr_torch.scales import Scale
from mspr_torch.verification import CoarseToFine

N, DIM = 300, 8
T = 180
SIZES = (6, 12, 24)


def walk(seed: int, n: int = N) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, DIM, generator=g).cumsum(0) * 0.3 + torch.randn(n, DIM, generator=g)


def pair_with(odometry: bool) -> RoutePair:
    frames = np.zeros((N, 1, 1, 3), dtype=np.uint8)
    # a slower query, several frames per distance step: nearest-frame resampling would look ahead
    odo = np.arange(N, dtype=np.float64) * 0.7 if odometry else None
    ref = Route("ref", frames, odometry_m=np.arange(N, dtype=np.float64) if odometry else None)
    qry = Route("qry", frames, odometry_m=odo)
    return RoutePair("walk", ref, qry, frame_tolerance_mask(N, N, 2), {"frames": 2})


def answers(pair, ref, qry, centring, speed_search):
    bank = HeadBank([Scale(size=s, offsets=2) for s in SIZES], in_dim=DIM)
    inputs = build_inputs(pair, ref, qry, bank, SequenceMatcher(), torch.device("cpu"),
                          centring=centring, centring_warmup_frames=20, speed_search=speed_search)
    out = {}
    for method in (MultiScale(verifier=CoarseToFine), SingleScales()):
        for r in method.run(type(method).__name__, inputs).results:
            out[r.name] = r.match
    return out


def changed_before(a: dict, b: dict, t: int) -> list[str]:
    """Names of results whose answers or confidences at frames 0..t differ."""
    bad = []
    for name in a:
        ma, mb = a[name], b[name]
        same = torch.equal(ma.index[: t + 1], mb.index[: t + 1]) and torch.equal(ma.cost[: t + 1], mb.cost[: t + 1])
        if not same:
            bad.append(name)
    return bad


# t = 178: the query (0.7 m per frame) is 0.4 m short of a 1 m step, and frame 179 is
# nearer to that step than frame 178 is: a nearest-frame resampling would look ahead.
@pytest.mark.parametrize("odometry", [False, True], ids=["frames+speed_search", "distance_steps"])
@pytest.mark.parametrize("T", [178, 180])
def test_later_frames_change_no_earlier_answer(odometry, T):
    pair = pair_with(odometry)
    base = walk(0)
    ref = base + 0.3 * torch.randn(N, DIM, generator=torch.Generator().manual_seed(1))
    qry = base + 0.3 * torch.randn(N, DIM, generator=torch.Generator().manual_seed(2)) + 2.0  # appearance shift
    other = qry.clone()
    other[T + 1 :] = walk(9, N - T - 1) + 5.0  # another future
    speed = SpeedSearch(count=9, when="never" if odometry else "auto")
    a = answers(pair, ref, qry, "causal", speed)
    b = answers(pair, ref, other, "causal", speed)
    assert a["MultiScale"].answered[: T + 1].sum() > T // 2  # answers exist to compare
    assert changed_before(a, b, T) == []
    # and the future does matter after t (the perturbation is real)
    assert not torch.equal(a["MultiScale"].index[T + 30 :], b["MultiScale"].index[T + 30 :])


def test_offline_centring_is_not_causal():
    pair = pair_with(False)
    base = walk(0)
    ref = base + 0.3 * torch.randn(N, DIM, generator=torch.Generator().manual_seed(1))
    qry = base + 0.3 * torch.randn(N, DIM, generator=torch.Generator().manual_seed(2))
    other = qry.clone()
    other[T + 1 :] += 3.0
    a = answers(pair, ref, qry, "offline", None)
    b = answers(pair, ref, other, "offline", None)
    assert "MultiScale" in changed_before(a, b, T)
