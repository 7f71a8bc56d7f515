"""Nearest-neighbour baseline against brute force."""

from __future__ import annotations

import pytest
import torch

from mspr_torch.baselines import nearest_neighbour


def brute_force(query: torch.Tensor, ref: torch.Tensor, k: int):
    index, cost, ranked = [], [], []
    for q in query:
        d = [float(((q - r) ** 2).sum()) for r in ref]
        order = sorted(range(len(ref)), key=lambda j: d[j])
        index.append(order[0])
        cost.append(d[order[0]])
        ranked.append((order + [-1] * k)[:k])
    return torch.tensor(index), torch.tensor(cost, dtype=torch.float64), torch.tensor(ranked)


@pytest.mark.parametrize("chunk_size", [None, 3])
@pytest.mark.parametrize("k", [1, 5, 30])
def test_matches_brute_force(k, chunk_size):
    g = torch.Generator().manual_seed(k)
    query = torch.randn(11, 6, generator=g, dtype=torch.float64)
    ref = torch.randn(17, 6, generator=g, dtype=torch.float64)
    m = nearest_neighbour(query, ref, k=k, chunk_size=chunk_size)
    index, cost, ranked = brute_force(query, ref, k)
    assert torch.equal(m.index, index)
    torch.testing.assert_close(m.cost, cost, rtol=1e-12, atol=1e-12)
    assert torch.equal(m.ranked, ranked)  # k > R pads with -1
    assert m.answered.all()


def test_float32_and_exact_duplicates():
    ref = torch.randn(20, 8, generator=torch.Generator().manual_seed(0))
    m = nearest_neighbour(ref[[3, 7, 19]], ref, k=2)
    assert m.index.tolist() == [3, 7, 19]
    assert m.cost.dtype == torch.float32 and (m.cost >= 0).all() and (m.cost < 1e-4).all()


def test_bad_shapes():
    with pytest.raises(ValueError, match="same E"):
        nearest_neighbour(torch.zeros(3, 4), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="k must be"):
        nearest_neighbour(torch.zeros(3, 4), torch.zeros(5, 4), k=0)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gpu_matches_cpu():
    query = torch.randn(50, 16, dtype=torch.float64)
    ref = torch.randn(70, 16, dtype=torch.float64)
    cpu = nearest_neighbour(query, ref)
    gpu = nearest_neighbour(query.cuda(), ref.cuda())
    assert torch.equal(gpu.ranked.cpu(), cpu.ranked)
