"""Distances, normalisations, single-scale recognition and resampling against plain loops."""

import numpy as np
import pytest
import torch

from mspr_torch.match import Match
from mspr_torch.matching import (
    ScaleDistances,
    ScaleEmbeddings,
    SequenceMatcher,
    center_per_traverse,
    match_to_frames,
    pairwise_sq_dist,
    resample_by_distance,
    sequence_cost_speeds,
    sliding_zscore,
    zscore_rows,
)


def test_pairwise_sq_dist_matches_cdist_batched():
    g = torch.Generator().manual_seed(0)
    q, r = torch.randn(3, 7, 5, generator=g, dtype=torch.float64), torch.randn(3, 9, 5, generator=g, dtype=torch.float64)
    got = pairwise_sq_dist(q, r)
    torch.testing.assert_close(got, torch.cdist(q, r) ** 2)
    assert (pairwise_sq_dist(q, q) >= 0).all()
    with pytest.raises(ValueError, match="leading dims"):
        pairwise_sq_dist(q, r[:2])


def test_normalisations_by_hand():
    g = torch.Generator().manual_seed(1)
    d = torch.rand(4, 11, generator=g, dtype=torch.float64)
    z = zscore_rows(d)
    torch.testing.assert_close(z[2], (d[2] - d[2].mean()) / d[2].std(unbiased=False))
    lc = sliding_zscore(d, 5)
    for r in (0, 5, 10):
        win = d[1, max(0, r - 2) : r + 3]
        torch.testing.assert_close(lc[1, r], (d[1, r] - win.mean()) / win.std(unbiased=False))
    c = center_per_traverse(d[:, :3], d[:, 3:6])
    torch.testing.assert_close(c.query.mean(0), torch.zeros(3, dtype=torch.float64))


def _zscore_reference(row: torch.Tensor) -> torch.Tensor:
    """Plain z-score of one row over its finite entries, in float64 (infinite entries stay)."""
    fin = [float(v) for v in row.tolist() if np.isfinite(v)]
    mean = sum(fin) / len(fin)
    std = (sum((v - mean) ** 2 for v in fin) / len(fin)) ** 0.5
    return torch.tensor([(float(v) - mean) / std for v in row.tolist()], dtype=torch.float64)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("statistics", ["sums", "torch"])
def test_zscore_rows_equals_plain_reference(dtype, statistics):
    g = torch.Generator().manual_seed(2)
    d = (torch.rand(3, 5, 17, generator=g, dtype=torch.float64) * 40 + 3).to(dtype)
    z = zscore_rows(d, statistics=statistics)
    want = torch.stack([_zscore_reference(row) for row in d.reshape(-1, 17)]).reshape(3, 5, 17)
    tol = {"rtol": 1e-5, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 1e-12, "atol": 1e-12}
    torch.testing.assert_close(z.double(), want, **tol)
    assert z.dtype == dtype and z.data_ptr() != d.data_ptr()
    # in place (out=dist, also on a strided view) and into another tensor: the same bits
    buf = torch.zeros(3, 5, 20, dtype=dtype)
    view = buf[:, :, :17]
    view.copy_(d)
    assert zscore_rows(view, statistics=statistics, out=view) is view
    assert torch.equal(view, z)
    other = torch.empty_like(d)
    assert zscore_rows(d, statistics=statistics, out=other) is other
    assert torch.equal(other, z)
    assert torch.equal(zscore_rows(d[0, 1], statistics=statistics), z[0, 1])  # one (R,) row
    # a constant row is floored at eps, not divided by 0
    flat = torch.full((2, 4), 3.0, dtype=dtype)
    assert torch.equal(zscore_rows(flat, statistics=statistics), torch.zeros_like(flat))


def test_zscore_rows_ignore_inf():
    g = torch.Generator().manual_seed(3)
    d = torch.rand(4, 12, generator=g, dtype=torch.float64)
    with_inf = d.clone()
    with_inf[0, 3:5] = float("inf")
    with_inf[2, 11] = float("inf")
    z = zscore_rows(with_inf, ignore_inf=True)
    for row, want in zip(z, (_zscore_reference(r) for r in with_inf)):
        torch.testing.assert_close(row, want, rtol=1e-12, atol=1e-12)
    assert torch.isinf(z[0, 3:5]).all() and torch.isinf(z[2, 11])
    # on finite rows it is the plain z-score, bit for bit
    assert torch.equal(zscore_rows(d, ignore_inf=True), zscore_rows(d))
    x = with_inf.clone()
    zscore_rows(x, ignore_inf=True, out=x)
    assert torch.equal(x, z)
    with pytest.raises(ValueError, match="ignore_inf"):
        zscore_rows(d, ignore_inf=True, statistics="torch")
    with pytest.raises(ValueError, match="statistics"):
        zscore_rows(d, statistics="welford")
    with pytest.raises(ValueError, match="float"):
        zscore_rows(torch.ones(3, 4, dtype=torch.long))


def test_zscore_rows_statistics_keep_each_callers_bits():
    """"torch" is torch.std_mean exactly; "sums" the two-pass sums of the window costs."""
    g = torch.Generator().manual_seed(5)
    d = torch.rand(6, 50, generator=g) * 10
    std, mean = torch.std_mean(d, dim=-1, keepdim=True, correction=0)
    assert torch.equal(zscore_rows(d, statistics="torch"), (d - mean) / std.clamp_min(1e-8))
    n = d.shape[-1]
    centred = d - d.sum(-1, keepdim=True) / n
    std = torch.linalg.vector_norm(centred, dim=-1, keepdim=True) / n**0.5
    assert torch.equal(zscore_rows(d), centred / std.clamp_min(1e-8))


def loop_recognise(query, ref, size, stride, anchor):
    """Algorithm 1 with explicit loops: per window best (start, head); per frame aligned answer."""
    m, n_q, _ = query.shape
    n_r = ref.shape[1]
    idx = torch.full((n_q,), -1, dtype=torch.long)
    cost = torch.full((n_q,), float("inf"), dtype=query.dtype)
    a = size - 1 if anchor == "end" else size // 2
    before = stride - 1 if anchor == "end" else stride // 2
    for w in range(0, n_q - size + 1, stride):
        best, best_p = float("inf"), -1
        for h in range(m):
            for p in range(n_r - size + 1):
                c = sum(float(((query[h, w + t] - ref[h, p + t]) ** 2).sum()) for t in range(size))
                if c < best:
                    best, best_p = c, p
        for j in range(stride):
            f = w + a - before + j
            idx[f] = best_p + f - w
            cost[f] = best
    return idx, cost


@pytest.mark.parametrize("stride,anchor", [(1, "end"), (1, "center"), (3, "end"), (4, "center"), (4, "end")])
def test_recognition_equals_loop(stride, anchor):
    g = torch.Generator().manual_seed(stride)
    ref = torch.randn(2, 30, 4, generator=g, dtype=torch.float64)
    query = ref[:, 3:28] + 0.7 * torch.randn(2, 25, 4, generator=g, dtype=torch.float64)
    out = SequenceMatcher(stride=stride, anchor=anchor, chunk_rows=5, top_k=3)(ScaleEmbeddings(4, query, ref))
    idx, cost = loop_recognise(query, ref, 4, stride, anchor)
    assert torch.equal(out.match.index, idx)
    torch.testing.assert_close(out.match.cost, cost)
    assert out.match.ranked.shape == (25, 3)
    answered = out.match.index >= 0
    assert torch.equal(out.match.ranked[answered, 0], out.match.index[answered])
    assert torch.isinf(out.match.cost[~answered]).all()


def test_speed_search_recovers_faster_query():
    # Query driven 1.25x faster: query frame i shows reference frame ~1.25 i.
    g = torch.Generator().manual_seed(3)
    ref = torch.randn(200, 8, generator=g)
    src = torch.floor(torch.arange(150) * 1.25 + 0.5).long().clamp(max=199)
    query = ref[src] + 0.6 * torch.randn(150, 8, generator=g)
    emb = ScaleEmbeddings(16, query, ref)
    plain = SequenceMatcher()(emb).match
    fast = SequenceMatcher(speeds=[0.8, 1.0, 1.25])(emb)
    ok = fast.match.index >= 0
    err_fast = (fast.match.index[ok] - src[ok]).abs()
    err_plain = (plain.index[ok] - src[ok]).abs()
    assert (err_fast <= 1).float().mean() > 0.95
    assert (fast.speed[fast.ref_start >= 0] == 1.25).float().mean() > 0.9
    assert (err_fast <= 1).float().mean() > (err_plain <= 1).float().mean()


def test_resampling_round_trip():
    # Query at half the reference speed: two frames per metre step of the reference.
    ref_d = np.arange(50, dtype=np.float64)  # 1 m per frame
    q_d = np.arange(100, dtype=np.float64) * 0.5
    rs_r, rs_q = resample_by_distance(ref_d, 1.0), resample_by_distance(q_d, 1.0)
    assert rs_r.frames.tolist() == list(range(50))
    assert rs_q.frames.tolist() == list(range(0, 100, 2))[:50]
    # an identity match in step space maps back to query frame i -> reference frame ~i/2
    m = Match(torch.arange(50), torch.zeros(50))
    back = match_to_frames(m, rs_q, rs_r)
    assert back.index.shape == (100,)
    assert (back.index - torch.arange(100) // 2).abs().max() <= 1
    with pytest.raises(ValueError, match="non-decreasing"):
        resample_by_distance(np.array([0.0, 2.0, 1.0]), 1.0)


def test_bad_arguments():
    emb = ScaleEmbeddings(4, torch.randn(10, 3), torch.randn(12, 3))
    with pytest.raises(ValueError, match="stride"):
        SequenceMatcher(stride=5)(emb)
    with pytest.raises(ValueError, match="anchor"):
        SequenceMatcher(anchor="start")
    with pytest.raises(ValueError, match="size"):
        ScaleEmbeddings(20, torch.randn(10, 3), torch.randn(12, 3))


def _reference_window_costs(query, ref, size):
    """(M, Q', P) float64 window costs from an explicit loop over window frames t."""
    d = torch.cdist(query.double(), ref.double()) ** 2  # [M, Q, R]
    n_q, n_r = d.shape[1:]
    out = torch.zeros(d.shape[0], n_q - size + 1, n_r - size + 1, dtype=torch.float64)
    for t in range(size):
        out += d[:, t : t + n_q - size + 1, t : t + n_r - size + 1]
    return out


@pytest.mark.parametrize("size,n_r,top_k,chunk", [(6, 200, 1, 512), (12, 150, 5, 37), (40, 90, 3, 8),
                                                   (3, 70, 80, 512), (1, 64, 2, 16)])
def test_argmins_and_ranking_equal_reference(size, n_r, top_k, chunk):
    # P below, at and above the argmin group size; chunks smaller and larger than S.
    g = torch.Generator().manual_seed(size)
    ref = torch.randn(3, n_r, 8, generator=g)
    query = ref[:, 5 : n_r - 5] + 0.4 * torch.randn(3, n_r - 10, 8, generator=g)
    out = SequenceMatcher(chunk_rows=chunk, top_k=top_k)(ScaleEmbeddings(size, query, ref))
    want = _reference_window_costs(query, ref, size)  # [M, K, P]
    best, head = want.min(0)  # [K, P]
    vals, idx = torch.topk(best, min(top_k, best.shape[1]), dim=1, largest=False)
    assert torch.equal(out.ref_start, idx[:, 0])
    assert torch.equal(out.head, head.gather(1, idx[:, :1]).squeeze(1))
    torch.testing.assert_close(out.cost.double(), vals[:, 0], rtol=1e-5, atol=1e-4)
    k = out.window_start + size - 1  # anchor "end": frame served by each window
    assert torch.equal(out.match.ranked[k] - (size - 1), idx)


@pytest.mark.parametrize("normalise", [False, True])
@pytest.mark.parametrize("zscore", [False, True])
def test_window_costs_equal_reference(normalise, zscore):
    g = torch.Generator().manual_seed(4)
    ref = torch.randn(4, 120, 6, generator=g, dtype=torch.float64)
    query = ref[:, 4:104] + 0.5 * torch.randn(4, 100, 6, generator=g, dtype=torch.float64)
    size = 9
    mt = SequenceMatcher(zscore_rows=zscore, stride=3)
    scale = ScaleEmbeddings(size, query, ref)
    for starts in (torch.arange(10, 40, 3), torch.tensor([0, 1, 5, 30, 91])):
        cost, choice = mt.window_costs(scale, starts, normalise_windows=normalise)
        d = pairwise_sq_dist(query, ref)
        if zscore:
            d = zscore_rows(d)
        want = torch.zeros(4, starts.numel(), 120 - size + 1, dtype=torch.float64)
        for i, w in enumerate(starts.tolist()):
            for t in range(size):
                want[:, i] += d[:, w + t, t : t + 120 - size + 1]
        if normalise:
            want = (want - want.mean(-1, keepdim=True)) / want.std(-1, unbiased=False, keepdim=True)
        best, head = want.min(0)
        torch.testing.assert_close(cost, best, rtol=1e-9, atol=1e-9)
        assert torch.equal(choice, head)


def test_float32_matcher_same_argmins_as_float64():
    # A 1,500-frame route, 4 heads, S = 96: float32 sums pick the float64 argmins.
    g = torch.Generator().manual_seed(5)
    ref = torch.randn(4, 1500, 32, generator=g, dtype=torch.float64) * 3 + 10
    query = ref[:, 20:1220] + 1.5 * torch.randn(4, 1200, 32, generator=g, dtype=torch.float64)
    for size in (6, 96):
        r64 = SequenceMatcher()(ScaleEmbeddings(size, query, ref))
        r32 = SequenceMatcher()(ScaleEmbeddings(size, query.float(), ref.float()))
        assert torch.equal(r32.ref_start, r64.ref_start)
        # dominated by the float32 expansion |q|^2 + |r|^2 - 2 q.r of large-norm embeddings
        torch.testing.assert_close(r32.cost.double(), r64.cost, rtol=1e-4, atol=0)


def test_pairwise_sq_dist_float32_and_clamped():
    g = torch.Generator().manual_seed(6)
    q = torch.randn(2, 50, 64, generator=g) * 4
    r = torch.cat([q[:, :10], torch.randn(2, 40, 64, generator=g)], dim=1)  # exact duplicates
    got = pairwise_sq_dist(q, r)
    want = torch.cdist(q.double(), r.double()) ** 2
    assert (got >= 0).all()
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=64 * 2e-7 * 32 * 4)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_matcher_cuda_equals_cpu():
    g = torch.Generator().manual_seed(9)
    ref = torch.randn(4, 900, 64, generator=g)
    query = ref[:, 30:830] + 0.5 * torch.randn(4, 800, 64, generator=g)
    for size in (6, 96):
        cpu = SequenceMatcher(top_k=5)(ScaleEmbeddings(size, query, ref))
        gpu = SequenceMatcher(top_k=5)(ScaleEmbeddings(size, query.cuda(), ref.cuda()))
        assert torch.equal(gpu.ref_start.cpu(), cpu.ref_start)
        torch.testing.assert_close(gpu.cost.cpu(), cpu.cost, rtol=1e-5, atol=1e-3)


def test_window_costs_with_speeds_normalised_equal_reference():
    """Speed lines leaving the reference are +inf: left out of each row's z-score."""
    g = torch.Generator().manual_seed(6)
    ref = torch.randn(2, 60, 5, generator=g, dtype=torch.float64)
    query = ref[:, 3:53] + 0.3 * torch.randn(2, 50, 5, generator=g, dtype=torch.float64)
    size, speeds = 6, [0.8, 1.0, 1.25]
    mt = SequenceMatcher(speeds=speeds)
    starts = torch.arange(5, 25)
    cost, choice = mt.window_costs(ScaleEmbeddings(size, query, ref), starts, normalise_windows=True)
    seq = sequence_cost_speeds(pairwise_sq_dist(query, ref), size, speeds)[:, :, starts]  # [M,V,k,R]
    rows = seq.flatten(0, 1)  # [M*V, k, R]
    want = torch.stack([torch.stack([_zscore_reference(r) for r in head]) for head in rows])
    best, pick = want.min(0)
    torch.testing.assert_close(cost, best, rtol=1e-9, atol=1e-9)
    fin = torch.isfinite(best)
    assert torch.equal(choice[fin], pick[fin])


def _random_scales(n_q=90, n_r=70, dim=5, heads=3, seed=11):
    g = torch.Generator().manual_seed(seed)
    return [ScaleEmbeddings(s, torch.randn(heads, n_q, dim, generator=g), torch.randn(heads, n_r, dim, generator=g))
            for s in (4, 8, 16)]


def test_distances_shown_through_frames_equal_resampled_embeddings():
    # a speed hypothesis: rows repeated and skipped
    frames = torch.tensor([0, 0, 1, 2, 4, 5, 5, 6] + list(range(8, 80)), dtype=torch.long)
    matcher = SequenceMatcher()
    for sc in _random_scales():
        full = matcher.frame_distances(sc, sc.query)
        via_frames = matcher(ScaleDistances(sc.size, full, frames))
        resampled = matcher(ScaleEmbeddings(sc.size, sc.query[:, frames], sc.ref))
        assert torch.equal(via_frames.ref_start, resampled.ref_start)
        assert torch.allclose(via_frames.cost, resampled.cost, rtol=1e-5, atol=1e-5)
        assert ScaleDistances(sc.size, full, frames).n_query == frames.numel()


def test_window_best_equals_window_costs_and_its_argmin():
    matcher = SequenceMatcher()
    for sc in _random_scales():
        starts = torch.arange(3, 40, dtype=torch.long)
        for norm in (False, True):
            cost, choice = matcher.window_costs(sc, starts, normalise_windows=norm)
            cost2, best, arg, head = matcher.window_best(sc, starts, normalise_windows=norm)
            want_best, want_arg = cost.min(dim=1)
            assert torch.equal(cost, cost2) and torch.equal(best, want_best) and torch.equal(arg, want_arg)
            assert torch.equal(head, choice.gather(1, arg[:, None]).squeeze(1))


def test_window_best_takes_the_lowest_head_on_ties():
    g = torch.Generator().manual_seed(3)
    q, r = torch.randn(1, 30, 4, generator=g), torch.randn(1, 25, 4, generator=g)
    sc = ScaleEmbeddings(5, q.expand(3, -1, -1).contiguous(), r.expand(3, -1, -1).contiguous())  # equal heads
    _, _, _, head = SequenceMatcher().window_best(sc, torch.arange(0, 20, dtype=torch.long))
    assert bool((head == 0).all())


def test_scale_distances_frames_are_checked():
    d = torch.rand(2, 10, 12)
    with pytest.raises(ValueError, match="frames must index"):
        ScaleDistances(3, d, torch.tensor([0, 10]))
    with pytest.raises(ValueError, match="long tensor"):
        ScaleDistances(3, d, torch.tensor([0.0, 1.0]))


def test_copy_rows_writes_the_selected_rows_into_a_strided_buffer():
    d = torch.rand(3, 20, 9)
    frames = torch.tensor([0, 0, 2, 3, 3, 7, 19], dtype=torch.long)
    buf = torch.zeros(3, 8, 12)
    ScaleDistances(2, d, frames).copy_rows(1, 6, buf[:, :5, :9])
    assert torch.equal(buf[:, :5, :9], d[:, frames[1:6]]) and bool((buf[:, :, 9:] == 0).all())
    ScaleDistances(2, d).copy_rows(4, 9, buf[:, :5, :9])
    assert torch.equal(buf[:, :5, :9], d[:, 4:9])

