"""MahalanobisHead and HeadBank: initialisation, shapes, keys, per-scale embeddings."""

from __future__ import annotations

import pytest
import torch

from mspr_torch.heads import HeadBank, MahalanobisHead
from mspr_torch.scales import Scale, make_scales


def test_head_starts_euclidean_and_low_rank():
    x = torch.randn(7, 5, dtype=torch.float64)
    y = torch.randn(4, 5, dtype=torch.float64)
    head = MahalanobisHead(5).double()
    torch.testing.assert_close(head.distance(x, y), torch.cdist(x, y) ** 2)
    low = MahalanobisHead(5, 2).double()
    assert low(x).shape == (7, 2)
    torch.testing.assert_close(low(x), x[:, :2])  # first E rows of the identity
    with torch.no_grad():
        head.L.copy_(torch.randn(5, 5, dtype=torch.float64))
    d = ((x[:, None] - y[None]) @ head.metric() * (x[:, None] - y[None])).sum(-1)
    torch.testing.assert_close(head.distance(x, y), d)  # (x-y)^T L^T L (x-y)
    with pytest.raises(ValueError, match="out_dim"):
        MahalanobisHead(5, 6)
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        head(torch.randn(3, 4))


def test_bank_keys_embed_and_scales():
    scales = make_scales(6, 2.0, 3, offsets=4)
    bank = HeadBank(scales, in_dim=8, out_dim=3)
    assert bank.L.shape == (12, 3, 8)
    assert bank.keys[:5] == ["s6_o1", "s6_o2", "s6_o3", "s6_o4", "s12_o1"]
    assert bank.index("s24_o2") == 9
    with torch.no_grad():
        bank.L.copy_(torch.randn(12, 3, 8))
    x = torch.randn(10, 8)
    emb = bank.embed(x)
    assert emb.shape == (12, 10, 3)
    for h, key in enumerate(bank.keys):
        torch.testing.assert_close(emb[h], x @ bank.L[h].T)
        torch.testing.assert_close(bank.head(key)(x), emb[h])
        torch.testing.assert_close(bank.embed_head(x, key), emb[h])
    assert bank.scale_slices() == {6: slice(0, 4), 12: slice(4, 8), 24: slice(8, 12)}
    torch.testing.assert_close(bank.embed_scale(x, 12), emb[4:8])
    with pytest.raises(KeyError, match="s7_o1"):
        bank.index("s7_o1")
    with pytest.raises(ValueError, match=r"\(N, 8\)"):
        bank.embed(torch.randn(3, 9))


def test_bank_load_heads_checks_shape():
    a = HeadBank([Scale(6, 2)], in_dim=4)
    b = HeadBank([Scale(6, 2)], in_dim=4)
    with torch.no_grad():
        a.L.mul_(3.0)
    b.load_heads(a)
    assert torch.equal(a.L, b.L)
    with pytest.raises(ValueError, match="feature size 4 vs 5"):
        HeadBank([Scale(6, 2)], in_dim=5).load_heads(a.state_dict())
