"""sequence_cost and sequence_cost_speeds against plain loops."""

import pytest
import torch

from mspr_torch.matching import pairwise_sq_dist, sequence_cost, sequence_cost_speeds, speed_offsets


def loop_sequence_cost(dist: torch.Tensor, length: int) -> torch.Tensor:
    q, r = dist.shape
    out = torch.zeros(q - length + 1, r - length + 1, dtype=torch.float64)
    d = dist.double()
    for i in range(q - length + 1):
        for p in range(r - length + 1):
            out[i, p] = sum(d[i + t, p + t] for t in range(length))
    return out


def diagonal_reference(dist: torch.Tensor, length: int) -> torch.Tensor:
    """Vectorised over (q, p) but a plain loop over t, in float64."""
    q, r = dist.shape
    d = dist.double()
    out = torch.zeros(q - length + 1, r - length + 1, dtype=torch.float64)
    for t in range(length):
        out += d[t : t + q - length + 1, t : t + r - length + 1]
    return out


@pytest.mark.parametrize("q,r,length,chunk", [(20, 30, 5, 3), (30, 17, 1, 4), (41, 40, 7, 512),
                                              (25, 25, 25, 2), (12, 9, 9, 1)])
def test_equals_double_loop_float64(q, r, length, chunk):
    dist = torch.rand(q, r, dtype=torch.float64, generator=torch.Generator().manual_seed(q + r))
    got = sequence_cost(dist, length, chunk_rows=chunk)
    assert got.shape == (q - length + 1, r - length + 1)
    torch.testing.assert_close(got, loop_sequence_cost(dist, length), rtol=0, atol=1e-12)


# 3 * 2^k (term by term, then doublings), odd (blocks), 2^k, 25 * 8 (blocks, then doublings)
@pytest.mark.parametrize("length", [1, 2, 3, 5, 6, 12, 17, 24, 48, 64, 96, 97, 133, 200])
@pytest.mark.parametrize("chunk", [1, 64, 512])
def test_lengths_up_to_200_non_square(length, chunk):
    g = torch.Generator().manual_seed(length)
    dist = torch.rand(2, 230, 261, dtype=torch.float64, generator=g) * 4  # batched over 2 heads
    got = sequence_cost(dist, length, chunk_rows=chunk)
    assert got.shape == (2, 230 - length + 1, 261 - length + 1)
    for h in range(2):
        torch.testing.assert_close(got[h], diagonal_reference(dist[h], length), rtol=0, atol=1e-11)
    # float32: no term is ever subtracted, so |error| <= (S - 1) eps sum_t |d| per window.
    got32 = sequence_cost(dist.float(), length, chunk_rows=chunk)
    assert got32.dtype == torch.float32
    for h in range(2):
        ref = diagonal_reference(dist[h], length)
        bound = max(length - 1, 1) * torch.finfo(torch.float32).eps * ref + 1e-30
        err = (got32[h].double() - ref).abs()
        assert (err <= bound + ref * torch.finfo(torch.float32).eps).all(), err.max().item()


def test_tall_and_wide_and_negative_values():
    g = torch.Generator().manual_seed(7)
    for q, r in [(300, 40), (40, 300), (96, 96)]:
        dist = torch.randn(q, r, dtype=torch.float64, generator=g)  # z-scored costs are signed
        for length in (1, 6, 39, 40):
            torch.testing.assert_close(
                sequence_cost(dist, length, chunk_rows=50), diagonal_reference(dist, length), rtol=0, atol=1e-11
            )


def test_half_precision_is_summed_in_float32():
    g = torch.Generator().manual_seed(8)
    dist = (torch.rand(200, 150, generator=g) * 8).half()
    got = sequence_cost(dist, 96)
    assert got.dtype == torch.float16
    ref = diagonal_reference(dist.double(), 96)
    # only the final cast rounds: half has 11 significant bits
    assert ((got.double() - ref).abs() <= ref * 2**-10).all()


def test_real_like_distances_same_argmins():
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(300, 16, generator=g)
    query = ref[10:290] + 0.3 * torch.randn(280, 16, generator=g)
    dist = pairwise_sq_dist(query, ref)
    for length in (6, 20, 96):
        got = sequence_cost(dist, length).argmin(1)
        want = diagonal_reference(dist, length).argmin(1)
        assert torch.equal(got, want)


def test_precision_long_route_float32():
    # 5,000-frame route: float32 result vs float64, and vs a naive single prefix sum.
    g = torch.Generator().manual_seed(1)
    n, length = 5000, 50
    dist = torch.rand(n, 400, generator=g) * 100 + 1000  # large offset stresses prefix sums
    ref = diagonal_reference(dist, length)
    got = sequence_cost(dist, length)
    err = (got.double() - ref).abs().max().item()
    # Naive: one float32 prefix sum down the whole route, differenced.
    diag = torch.cumsum(dist[:, 0], 0)  # a column stands in for a diagonal
    naive = diag[length:] - diag[:-length]
    naive_ref = torch.cumsum(dist[:, 0].double(), 0)
    naive_err = (naive.double() - (naive_ref[length:] - naive_ref[:-length])).abs().max().item()
    eps = torch.finfo(torch.float32).eps
    # Bound independent of the route length and the chunking: (S - 1) eps * window sum.
    assert err <= (length - 1) * eps * ref.max().item()  # ~0.3 on sums of ~55,000
    assert err < naive_err / 10, (err, naive_err)  # 0.024 vs 0.47
    # and the same at the end of the route as at its start
    assert (got[-100:].double() - ref[-100:]).abs().max().item() <= (length - 1) * eps * ref.max().item()


def test_speeds_equal_plain_loop_and_unit_speed():
    g = torch.Generator().manual_seed(2)
    dist = torch.rand(23, 31, dtype=torch.float64, generator=g)
    length, first = 6, 5
    speeds = [0.8, 1.0, 1.25, 1.7]
    got = sequence_cost_speeds(dist, length, speeds, first_row=first, chunk_rows=4)
    assert got.shape == (4, 18, 31)
    for vi, v in enumerate(speeds):
        want = torch.full((18, 31), float("inf"), dtype=torch.float64)
        for q in range(18):
            off = speed_offsets(v, torch.arange(first + q, first + q + length))
            off = off - off[0]
            # |offset - round(v t)| <= 1 frame
            assert (off - torch.round(v * torch.arange(length).double()).long()).abs().max() <= 1
            for p in range(31):
                if p + off[-1] < 31:
                    want[q, p] = sum(dist[q + t, p + off[t]] for t in range(length))
        torch.testing.assert_close(got[vi], want, rtol=0, atol=1e-12)
    unit = got[1, :, : 31 - length + 1]
    torch.testing.assert_close(unit, sequence_cost(dist, length), rtol=0, atol=1e-12)
    assert torch.isinf(got[1, :, 31 - length + 1 :]).all()


def test_bad_inputs():
    with pytest.raises(ValueError, match="length"):
        sequence_cost(torch.rand(5, 5), 6)
    with pytest.raises(ValueError, match="dist"):
        sequence_cost(torch.rand(5), 2)
    with pytest.raises(ValueError, match="speeds"):
        sequence_cost_speeds(torch.rand(5, 5), 2, [0.0])


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_equals_cpu():
    dist = torch.rand(2, 700, 650)
    for length in (1, 8, 96, 200):
        cpu = sequence_cost(dist, length, chunk_rows=256)
        gpu = sequence_cost(dist.cuda(), length, chunk_rows=256)
        assert gpu.device.type == "cuda"
        torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-5, atol=1e-3)
        sp_cpu = sequence_cost_speeds(dist, length, [0.8, 1.25])
        sp_gpu = sequence_cost_speeds(dist.cuda(), length, [0.8, 1.25])
        torch.testing.assert_close(sp_gpu.cpu(), sp_cpu, rtol=1e-5, atol=1e-3)
