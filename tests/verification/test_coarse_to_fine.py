"""CoarseToFine modes against plain-loop references of Algorithm 2 and the coherence rule."""

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mspr_torch.matching import ScaleEmbeddings, SequenceMatcher
from mspr_torch.paths import PROJECT_ROOT
from mspr_torch.verification import CoarseToFine, MultiScaleMatch


def window_cost(query, ref, w, p, size):
    """min over heads of sum_t ||q[w+t] - r[p+t]||^2 (Eq. 7-8)."""
    return min(
        sum(float(((query[h, w + t] - ref[h, p + t]) ** 2).sum()) for t in range(size))
        for h in range(query.shape[0])
    )


def best_start(query, ref, w, size, lo=0, hi=None):
    hi = ref.shape[1] - size if hi is None else hi
    best, arg = float("inf"), -1
    for p in range(max(lo, 0), min(hi, ref.shape[1] - size) + 1):
        c = window_cost(query, ref, w, p, size)
        if c < best:
            best, arg = c, p
    return arg, best


def loop_paper(query, ref, sizes, margin):
    """Algorithm 2 with explicit loops, end anchors, stride 1."""
    n_q = query.shape[1]
    s1 = sizes[0]
    idx = torch.full((n_q,), -1, dtype=torch.long)
    cost = torch.full((n_q,), float("inf"), dtype=query.dtype)
    for a in range(max(sizes) - 1, n_q):
        w1 = a - s1 + 1
        best, best_p = float("inf"), -1
        for sc in sizes[1:]:
            pc, _ = best_start(query, ref, a - sc + 1, sc)
            p, c = best_start(query, ref, w1, s1, pc - margin, pc + sc - s1 + margin)
            if c < best:
                best, best_p = c, p
        idx[a] = best_p + s1 - 1
        cost[a] = best
    return idx, cost


def small_problem(seed=0, n=26):
    g = torch.Generator().manual_seed(seed)
    ref = torch.randn(2, n + 4, 3, generator=g, dtype=torch.float64)
    query = ref[:, 2 : 2 + n] + 0.9 * torch.randn(2, n, 3, generator=g, dtype=torch.float64)
    return query, ref


@pytest.mark.parametrize("margin", [0, 2])
def test_paper_mode_equals_loop(margin):
    query, ref = small_problem()
    sizes = [3, 6, 9]
    out = CoarseToFine(mode="paper", fine_margin=margin, matcher=SequenceMatcher(chunk_rows=4))(
        [ScaleEmbeddings(s, query, ref) for s in reversed(sizes)]  # any order
    )
    assert isinstance(out, MultiScaleMatch) and out.sizes == (3, 6, 9)
    idx, cost = loop_paper(query, ref, sizes, margin)
    assert torch.equal(out.match.index, idx)
    torch.testing.assert_close(out.match.cost, cost)
    assert (out.match.index[: max(sizes) - 1] == -1).all()
    # per-scale hypotheses are the scales' own unrestricted argmins
    for s, hyp in zip(sizes, out.per_scale):
        for a in (10, 20):
            p, c = best_start(query, ref, a - s + 1, s)
            assert int(hyp.match.index[a]) == p + s - 1
            assert float(hyp.match.cost[a]) == pytest.approx(c)


def test_coherence_mode_equals_loop():
    query, ref = small_problem(seed=4)
    sizes, m = [3, 8], 1
    out = CoarseToFine(mode="coherence", fine_margin=m)([ScaleEmbeddings(s, query, ref) for s in sizes])
    for a in range(7, query.shape[1]):
        p1, c1 = best_start(query, ref, a - 2, 3)
        pc, _ = best_start(query, ref, a - 7, 8)
        ok = p1 - m < pc + 8 and pc < p1 + 3 + m
        assert int(out.match.index[a]) == (p1 + 2 if ok else -1)
        assert float(out.match.cost[a]) == (pytest.approx(c1) if ok else float("inf"))


def test_fused_mode_equals_loop():
    query, ref = small_problem(seed=5, n=20)
    sizes = [3, 6]
    out = CoarseToFine(mode="fused", fine_margin=1, scale_weights="equal")(
        [ScaleEmbeddings(s, query, ref) for s in sizes]
    )

    def zrow(w, s):
        per_head = []
        for h in range(2):
            row = torch.tensor([window_cost(query[h : h + 1], ref[h : h + 1], w, p, s)
                                for p in range(ref.shape[1] - s + 1)], dtype=torch.float64)
            per_head.append((row - row.mean()) / row.std(unbiased=False))
        return torch.stack(per_head).min(0).values

    for a in (8, 14, 19):
        z1, z2 = zrow(a - 2, 3), zrow(a - 5, 6)
        pc = int(z2.argmin())
        best, arg = float("inf"), -1
        for p in range(len(z1)):
            if not pc - 1 <= p <= pc + 6 - 3 + 1 or not 0 <= p - 3 < len(z2):
                continue
            f = 0.5 * (z1[p] + z2[p - 3])
            if f < best:
                best, arg = float(f), p
        assert int(out.match.index[a]) == arg + 2
        assert float(out.match.cost[a]) == pytest.approx(best)


def test_single_scale_is_plain_recognition():
    query, ref = small_problem()
    emb = ScaleEmbeddings(5, query, ref)
    plain = SequenceMatcher()(emb).match
    for mode in ("paper", "coherence"):  # raw costs: exactly Algorithm 1
        out = CoarseToFine(mode=mode)([emb])
        assert torch.equal(out.match.index, plain.index)
        torch.testing.assert_close(out.match.cost, plain.cost)


def test_errors():
    q, r = small_problem()
    with pytest.raises(ValueError, match="mode"):
        CoarseToFine(mode="best")
    with pytest.raises(ValueError, match="speed"):
        CoarseToFine(matcher=SequenceMatcher(speeds=[0.9, 1.1]))
    with pytest.raises(ValueError, match="same traverses"):
        CoarseToFine()([ScaleEmbeddings(3, q, r), ScaleEmbeddings(6, q[:, :20], r)])


@pytest.mark.parametrize("name", ["paper", "coarse_to_fine", "coherence"])
def test_configs_instantiate(name):
    cfg = OmegaConf.load(PROJECT_ROOT / "conf" / "verification" / f"{name}.yaml")
    matcher = instantiate(OmegaConf.load(PROJECT_ROOT / "conf" / "matching" / "sequence.yaml"))
    assert isinstance(matcher, SequenceMatcher)
    ver = instantiate(cfg, matcher=matcher)
    assert isinstance(ver, CoarseToFine) and ver.matcher is matcher
    q, r = small_problem()
    out = ver([ScaleEmbeddings(s, q, r) for s in (3, 6)])
    assert out.match.index.shape == (q.shape[1],)
