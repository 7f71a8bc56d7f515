"""Query centring: causal running mean (batch and one frame at a time) against a plain loop."""

from __future__ import annotations

import pytest
import torch

from mspr_torch.matching import RunningCentring, causal_centre, center_per_traverse, centre_pair, centring_mode


def test_causal_centring_equals_a_plain_loop_and_the_streaming_state():
    g = torch.Generator().manual_seed(0)
    q = torch.randn(50, 4, generator=g) + 3.0
    prior = torch.randn(4, generator=g)
    w = 7.0
    out = causal_centre(q, prior, w)
    running = RunningCentring(prior, w)
    for t in range(50):
        mean = (q[: t + 1].double().sum(0) + w * prior.double()) / (t + 1 + w)
        torch.testing.assert_close(out[t], (q[t].double() - mean).float())
        assert torch.equal(running.step(q[t]), out[t])  # same formula, same order: bit for bit
    # frame 0 with no prior weight is the zero vector; with the prior it is centred on it
    assert torch.count_nonzero(causal_centre(q, prior, 0.0)[0]) == 0
    torch.testing.assert_close(causal_centre(q, prior, 1e9)[0], q[0] - prior)


def test_modes():
    g = torch.Generator().manual_seed(1)
    q, r = torch.randn(30, 3, generator=g) + 1, torch.randn(40, 3, generator=g) - 1
    off = centre_pair(q, r, "offline")
    old = center_per_traverse(q, r)
    assert torch.equal(off[0], old.query) and torch.equal(off[1], old.ref)
    none = centre_pair(q, r, "none")
    assert none[0] is q and none[1] is r
    cq, cr = centre_pair(q, r, "causal", 5.0)
    torch.testing.assert_close(cr, old.ref)
    # the prior is the reference's mean: in the centred space, the origin
    torch.testing.assert_close(cq, causal_centre(q - r.mean(0), torch.zeros(3), 5.0))
    assert centring_mode(True) == "offline" and centring_mode(False) == "none"
    assert centring_mode("Causal") == "causal"
    with pytest.raises(ValueError, match="center_per_traverse must be one of"):
        centring_mode("median")
    with pytest.raises(ValueError, match="centring_warmup_frames"):
        causal_centre(q, torch.zeros(3), -1.0)
