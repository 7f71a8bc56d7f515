"""CoarseToFine modes against plain-loop references of Algorithm 2, coherence and fused.

Strict references (``partial=False``) answer only where every scale's window fits; the
partial references verify each fine window with the coarser scales that fit around its
anchor.
"""

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mspr_torch.matching import ScaleEmbeddings, SequenceMatcher
from mspr_torch.paths import PROJECT_ROOT
from mspr_torch.verification import (
    AbsentScalesAsZero,
    AgreementFusedRule,
    CoarseToFine,
    CoherenceRule,
    FullHierarchy,
    FusedRule,
    GroupZScore,
    MultiScaleMatch,
    PaperRule,
    PartialHierarchy,
    RenormalisedMean,
    StoufferZ,
)

CALIBRATIONS = {"mean": RenormalisedMean, "stouffer": StoufferZ, "absent_zero": AbsentScalesAsZero,
                "group_zscore": GroupZScore}
EXPONENTS = {"equal": 0.0, "sqrt_length": 0.5, "length": 1.0}


def verifier(mode="fused", fine_margin=None, *, partial=True, scale_weights="length",
             partial_confidence="absent_zero", confidence="fused", matcher=None):
    """A CoarseToFine from the rule name and settings the loop references below speak of."""
    if mode == "paper":
        rule = PaperRule(fine_margin=0 if fine_margin is None else fine_margin)
    elif mode == "coherence":
        rule = CoherenceRule(fine_margin=2 if fine_margin is None else fine_margin)
    else:
        cls = AgreementFusedRule if confidence == "agreement" else FusedRule
        rule = cls(fine_margin=2 if fine_margin is None else fine_margin,
                   length_exponent=EXPONENTS[scale_weights])
    hierarchy = PartialHierarchy(CALIBRATIONS[partial_confidence]()) if partial else FullHierarchy()
    return CoarseToFine(rule=rule, hierarchy=hierarchy, matcher=matcher)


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
    out = verifier(mode="paper", fine_margin=margin, partial=False, matcher=SequenceMatcher(chunk_rows=4))(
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
    """Strict coherence: frames without a full coarse window get no answer."""
    query, ref = small_problem(seed=4)
    sizes, m = [3, 8], 1
    out = verifier(mode="coherence", fine_margin=m, partial=False)(
        [ScaleEmbeddings(s, query, ref) for s in sizes]
    )
    for a in range(7, query.shape[1]):
        p1, c1 = best_start(query, ref, a - 2, 3)
        pc, _ = best_start(query, ref, a - 7, 8)
        ok = p1 - m < pc + 8 and pc < p1 + 3 + m
        assert int(out.match.index[a]) == (p1 + 2 if ok else -1)
        assert float(out.match.cost[a]) == (pytest.approx(c1) if ok else float("inf"))
    assert (out.match.index[:7] == -1).all()


def z_row(query, ref, w, size):
    """The fused rule's per-window row: each head's window costs z-scored over starts, min over heads."""
    per_head = []
    for h in range(query.shape[0]):
        row = torch.tensor([window_cost(query[h : h + 1], ref[h : h + 1], w, p, size)
                            for p in range(ref.shape[1] - size + 1)], dtype=torch.float64)
        per_head.append((row - row.mean()) / row.std(unbiased=False))
    return torch.stack(per_head).min(0).values


def test_fused_mode_equals_loop():
    query, ref = small_problem(seed=5, n=20)
    sizes = [3, 6]
    out = verifier(mode="fused", fine_margin=1, scale_weights="equal", partial=False)(
        [ScaleEmbeddings(s, query, ref) for s in sizes]
    )

    for a in (8, 14, 19):
        z1, z2 = z_row(query, ref, a - 2, 3), z_row(query, ref, a - 5, 6)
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


def test_fused_answer_placed_by_the_short_windows_equals_loop():
    # the query runs at 1.25x, matched at equal speed: the 6-frame window's end drifts
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(2, 34, 3, generator=g, dtype=torch.float64)
    truth = (2 + 1.25 * torch.arange(20)).long()
    query = ref[:, truth] + 0.5 * torch.randn(2, 20, 3, generator=g, dtype=torch.float64)
    sizes = [3, 6]
    rule = FusedRule(fine_margin=1, length_exponent=0.0, position_frames=2, position_max_window=3)
    out = CoarseToFine(rule=rule, hierarchy=FullHierarchy())([ScaleEmbeddings(s, query, ref) for s in sizes])
    plain = verifier(mode="fused", fine_margin=1, scale_weights="equal", partial=False)(
        [ScaleEmbeddings(s, query, ref) for s in sizes])

    moved = 0
    for a in range(7, 20):
        z1, z2 = z_row(query, ref, a - 2, 3), z_row(query, ref, a - 5, 6)
        pc = int(z2.argmin())
        fused = {p: 0.5 * float(z1[p] + z2[p - 3]) for p in range(len(z1))
                 if pc - 1 <= p <= pc + 6 - 3 + 1 and 0 <= p - 3 < len(z2)}
        arg = min(fused, key=fused.get)
        # the fine scale alone re-picks the start within 2 frames; the confidence is the fused score there
        placed = min((p for p in fused if abs(p - arg) <= 2), key=lambda p: float(z1[p]))
        assert int(out.match.index[a]) == placed + 2
        assert float(out.match.cost[a]) == pytest.approx(fused[placed])
        assert int(plain.match.index[a]) == arg + 2
        moved += placed != arg
    assert moved > 0  # the option changes answers here, and brings them nearer the truth
    err = lambda m: (m.index[7:] - truth[7:]).abs().float().mean()  # noqa: E731
    assert err(out.match) < err(plain.match)
    with pytest.raises(ValueError, match="position_frames"):
        FusedRule(position_frames=-1)
    with pytest.raises(ValueError, match="position_max_window"):
        FusedRule(position_frames=2, position_max_window=0)


def test_single_scale_is_plain_recognition():
    query, ref = small_problem()
    emb = ScaleEmbeddings(5, query, ref)
    plain = SequenceMatcher()(emb).match
    for mode in ("paper", "coherence"):  # raw costs: exactly Algorithm 1
        out = verifier(mode=mode)([emb])
        assert torch.equal(out.match.index, plain.index)
        torch.testing.assert_close(out.match.cost, plain.cost)


def test_errors():
    q, r = small_problem()
    with pytest.raises(TypeError, match="CombinationRule"):
        CoarseToFine(rule="fused")
    with pytest.raises(TypeError, match="hierarchy"):
        CoarseToFine(hierarchy=True)
    with pytest.raises(ValueError, match="fine_margin"):
        FusedRule(fine_margin=-1)
    with pytest.raises(ValueError, match="speed"):
        CoarseToFine(matcher=SequenceMatcher(speeds=[0.9, 1.1]))
    with pytest.raises(ValueError, match="same traverses"):
        CoarseToFine()([ScaleEmbeddings(3, q, r), ScaleEmbeddings(6, q[:, :20], r)])


@pytest.mark.parametrize("name", ["paper", "coarse_to_fine", "coherence"])
def test_configs_instantiate(name):
    cfg = OmegaConf.load(PROJECT_ROOT / "conf" / "verification" / f"{name}.yaml")
    matcher = instantiate(OmegaConf.load(PROJECT_ROOT / "conf" / "matching" / "sequence.yaml"))
    assert isinstance(matcher, SequenceMatcher)
    ver = instantiate(cfg)(matcher=matcher)  # _partial_: the matcher comes at run time
    assert isinstance(ver, CoarseToFine) and ver.matcher is matcher
    assert ver.mode == {"paper": "paper", "coarse_to_fine": "fused", "coherence": "coherence"}[name]
    q, r = small_problem()
    out = ver([ScaleEmbeddings(s, q, r) for s in (3, 6)])
    assert out.match.index.shape == (q.shape[1],)


# ---------------------------------------------------------------- partial hierarchy
def anchor_at(size, anchor):
    return size - 1 if anchor == "end" else size // 2


def fitting(a, sizes, n_q, anchor):
    """Scales whose window of S frames fits around anchor frame a."""
    return [s for s in sizes if 0 <= a - anchor_at(s, anchor) and a - anchor_at(s, anchor) + s <= n_q]


class Costs:
    """Plain-loop window costs of one small problem, raw and z-scored per head."""

    def __init__(self, query, ref):
        self.query, self.ref = query, ref
        n_h, n_q, n_r = query.shape[0], query.shape[1], ref.shape[1]
        self.d = [[[float(((query[h, i] - ref[h, j]) ** 2).sum()) for j in range(n_r)]
                   for i in range(n_q)] for h in range(n_h)]
        self.n_r = n_r

    def row(self, h, w, s):
        return [sum(self.d[h][w + t][p + t] for t in range(s)) for p in range(self.n_r - s + 1)]

    def raw(self, w, s):
        """min over heads of the window costs (Eq. 7-8) against every reference start."""
        rows = [self.row(h, w, s) for h in range(len(self.d))]
        return [min(col) for col in zip(*rows)]

    def z(self, w, s):
        """min over heads of each head's row z-scored over reference starts."""
        out = []
        for h in range(len(self.d)):
            row = self.row(h, w, s)
            mean = sum(row) / len(row)
            std = (sum((v - mean) ** 2 for v in row) / len(row)) ** 0.5
            out.append([(v - mean) / std for v in row])
        return [min(col) for col in zip(*out)]


def argmin(row, allowed=None):
    best, arg = float("inf"), -1
    for p, v in enumerate(row):
        if (allowed is None or allowed(p)) and v < best:
            best, arg = v, p
    return arg, best


def overlap(p, s1, pc, sc, m):
    return p - m < pc + sc and pc < p + s1 + m


def loop_partial(costs, sizes, mode, margin, anchor, weights=None, calibration="mean",
                 confidence="fused"):
    """Per fine window: (anchor frame, answer start, confidence, number of fitting scales)."""
    n_q = costs.query.shape[1]
    s1 = sizes[0]
    out = []
    for w1 in range(n_q - s1 + 1):
        a = w1 + anchor_at(s1, anchor)
        avail = fitting(a, sizes, n_q, anchor)
        rows = {s: (costs.z if mode == "fused" else costs.raw)(a - anchor_at(s, anchor), s) for s in avail}
        hyp = {s: argmin(rows[s])[0] for s in avail}
        coarse = avail[1:]
        n_p1 = len(rows[s1])
        ranges = [{p for p in range(n_p1) if hyp[c] - margin <= p <= hyp[c] + c - s1 + margin}
                  for c in coarse]
        in_some_range = set().union(*ranges).__contains__
        if mode == "paper":
            if not coarse:
                p, c = argmin(rows[s1])
            else:
                cands = [argmin(rows[s1], r.__contains__) for r in ranges]
                p, c = min(cands, key=lambda pc: pc[1])  # first (finer) on ties
        elif mode == "coherence":
            p = hyp[s1]
            ok = all(overlap(p, s1, hyp[c], c, margin) for c in coarse)
            p, c = (p, rows[s1][p]) if ok else (-1, float("inf"))
        else:
            w = {s: weights[s] for s in avail}
            total = sum(w.values())
            wn = {s: v / total for s, v in w.items()}
            scores = []
            for p in range(n_p1):
                acc = 0.0
                for s in avail:
                    q = p + anchor_at(s1, anchor) - anchor_at(s, anchor)
                    acc = acc + wn[s] * rows[s][q] if 0 <= q < len(rows[s]) else float("inf")
                scores.append(acc)
            p, c = argmin(scores, in_some_range if coarse else None)
            if calibration == "stouffer":
                c = c / sum(v * v for v in wn.values()) ** 0.5
            elif calibration == "absent_zero":
                c = c * total / sum(weights[s] for s in sizes)
            if confidence == "agreement":
                c = c * sum(overlap(p, s1, hyp[k], k, margin) for k in coarse) / (len(sizes) - 1)
        out.append((a, p, c, len(avail)))
    if mode == "fused" and calibration == "group_zscore":
        for g in {n for *_, n in out}:
            vals = [c for _, _, c, n in out if n == g and c < float("inf")]
            mean = sum(vals) / len(vals)
            std = max((sum((v - mean) ** 2 for v in vals) / len(vals)) ** 0.5, 1e-8)
            out = [(a, p, (c - mean) / std if n == g and c < float("inf") else c, n) for a, p, c, n in out]
    return out


def check_frames(match, ref_loop, s1, anchor, n_q):
    answered = set()
    for a, p, c, _ in ref_loop:
        answered.add(a)
        want = -1 if p < 0 else p + anchor_at(s1, anchor)
        assert int(match.index[a]) == want, f"frame {a}"
        if p >= 0:
            assert float(match.cost[a]) == pytest.approx(c, abs=1e-9), f"frame {a}"
        else:
            assert float(match.cost[a]) == float("inf")
    for f in set(range(n_q)) - answered:
        assert int(match.index[f]) == -1


@pytest.fixture(scope="module")
def partial_problem():
    query, ref = small_problem(seed=7, n=24)
    return query, ref, Costs(query, ref)


@pytest.mark.parametrize("anchor", ["end", "center"])
@pytest.mark.parametrize("mode,margin", [("paper", 0), ("paper", 2), ("coherence", 1)])
def test_partial_paper_and_coherence_equal_loop(partial_problem, anchor, mode, margin):
    query, ref, costs = partial_problem
    sizes = [3, 6, 9]
    out = verifier(mode=mode, fine_margin=margin, matcher=SequenceMatcher(anchor=anchor, chunk_rows=5))(
        [ScaleEmbeddings(s, query, ref) for s in sizes]
    )
    ref_loop = loop_partial(costs, sizes, mode, margin, anchor)
    assert {n for *_, n in ref_loop} == {1, 2, 3}  # every kind of partial hierarchy occurs
    check_frames(out.match, ref_loop, 3, anchor, query.shape[1])
    # scales that do not fit have no hypothesis; those that fit have their own argmin
    for s, hyp in zip(sizes, out.per_scale):
        for a, *_ in ref_loop:
            if s in fitting(a, sizes, query.shape[1], anchor):
                p, _ = argmin(costs.raw(a - anchor_at(s, anchor), s))
                assert int(hyp.match.index[a]) == p + anchor_at(s, anchor)
            else:
                assert int(hyp.match.index[a]) == -1


@pytest.mark.parametrize("anchor", ["end", "center"])
@pytest.mark.parametrize("calibration", ["mean", "stouffer", "absent_zero", "group_zscore"])
@pytest.mark.parametrize("confidence", ["fused", "agreement"])
def test_partial_fused_equals_loop(partial_problem, anchor, calibration, confidence):
    query, ref, costs = partial_problem
    sizes = [3, 6, 9]
    out = verifier(
        mode="fused", fine_margin=1, scale_weights="length", partial_confidence=calibration,
        confidence=confidence, matcher=SequenceMatcher(anchor=anchor, chunk_rows=4),
    )([ScaleEmbeddings(s, query, ref) for s in sizes])
    ref_loop = loop_partial(costs, sizes, "fused", 1, anchor, weights={s: float(s) for s in sizes},
                            calibration=calibration, confidence=confidence)
    check_frames(out.match, ref_loop, 3, anchor, query.shape[1])


@pytest.mark.parametrize("mode", ["paper", "coherence", "fused"])
def test_partial_equals_strict_where_every_scale_fits(mode):
    query, ref = small_problem(seed=3)
    emb = [ScaleEmbeddings(s, query, ref) for s in (3, 6, 9)]
    strict = verifier(mode=mode, partial=False)(emb).match
    part = verifier(mode=mode, partial=True)(emb).match
    full = strict.answered | (torch.arange(query.shape[1]) >= 8)
    assert torch.equal(part.index[full], strict.index[full])
    torch.testing.assert_close(part.cost[full], strict.cost[full])
    assert (strict.index[:8] == -1).all() and (part.index[2:8] >= 0).all()


def test_option_errors():
    with pytest.raises(TypeError, match="PartialConfidence"):
        PartialHierarchy(confidence="max")
    with pytest.raises(ValueError, match="length_exponent"):
        FusedRule(length_exponent=-1)


def test_default_is_fused_partial_absent_zero():
    """The defaults of CoarseToFine() are those of conf/verification/coarse_to_fine.yaml."""
    default = CoarseToFine()
    conf = instantiate(OmegaConf.load(PROJECT_ROOT / "conf" / "verification" / "coarse_to_fine.yaml"))()
    for ver in (default, conf):
        assert type(ver.rule) is FusedRule and ver.rule.fine_margin == 2 and ver.rule.restrict
        assert ver.rule.length_exponent == 1.0
        assert isinstance(ver.hierarchy, PartialHierarchy)
        assert type(ver.hierarchy.confidence) is AbsentScalesAsZero


@pytest.mark.parametrize("mode,partial", [("fused", True), ("paper", True), ("paper", False)])
def test_scale_limit_verifies_as_the_smaller_hierarchy(mode, partial):
    """Windows under a scale limit of g get the answers of the g-scale hierarchy, the others the full one's."""
    query, ref = small_problem(seed=5, n=40)
    sizes = (3, 6, 12)
    emb = [ScaleEmbeddings(s, query, ref) for s in sizes]
    ver = verifier(mode=mode, partial=partial)
    limit = torch.full((query.shape[1],), 3, dtype=torch.long)
    limit[20:] = 2  # end anchors: windows ending at frames 20.. use scales 3 and 6 alone
    out = ver(emb, scale_limit=limit).match
    full, two = ver(emb).match, ver(emb[:2]).match
    # chunks group the windows otherwise: sums may round differently
    close = lambda a, b: torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)  # noqa: E731
    assert torch.equal(out.index[:20], full.index[:20]) and torch.equal(out.index[20:], two.index[20:])
    close(out.cost[:20], full.cost[:20])
    close(out.cost[20:], two.cost[20:])
    finite = torch.isfinite(two.cost[20:])
    assert finite.all() and not torch.allclose(full.cost[20:], two.cost[20:])  # the limit changes them
    # absent scales (max_scales) keep the full hierarchy's calibration: not the same thing
    if partial and mode == "fused":
        absent = ver(emb, max_scales=limit).match
        assert not torch.allclose(absent.cost[20:], two.cost[20:])
    with pytest.raises(ValueError, match="scale_limit must be"):
        ver(emb, scale_limit=limit[:-1])


@pytest.mark.parametrize("width,max_gap", [(1, 1), (4, 1), (5, 2), (8, 3), (64, 1)])
def test_chunks_of_runs_cover_in_order_without_long_gaps(width, max_gap):
    from mspr_torch.verification.coarse_to_fine import _chunks_of_runs

    g = torch.Generator().manual_seed(3)
    todo = torch.nonzero(torch.rand(200, generator=g) < 0.4).squeeze(1)  # scattered windows
    chunks = _chunks_of_runs(todo, width, max_gap)
    assert torch.equal(torch.cat(chunks), todo)
    for c in chunks:
        assert c.numel() >= 1
        assert int(c[-1] - c[0]) < width  # rows summed for a chunk: fewer than width windows' worth
        assert bool(((c[1:] - c[:-1]) <= max_gap).all())
    # greedy: two neighbouring chunks could not have been one
    for a, b in zip(chunks[:-1], chunks[1:]):
        assert int(b[0] - a[-1]) > max_gap or int(b[0] - a[0]) >= width
    # contiguous windows: the chunks of width windows taken in order
    run = torch.arange(10, 10 + 3 * width + 1)
    assert [c.tolist() for c in _chunks_of_runs(run, width, max_gap)] == [
        run[i : i + width].tolist() for i in range(0, run.numel(), width)]
    assert _chunks_of_runs(todo[:0], width, max_gap) == []


def test_interleaved_scale_limits_answer_as_each_hierarchy():
    """Windows limited to fewer scales in many short runs (a changing speed) get each hierarchy's answers."""
    query, ref = small_problem(seed=7, n=60)
    sizes = (3, 6, 12)
    emb = [ScaleEmbeddings(s, query, ref) for s in sizes]
    ver = verifier(mode="fused", partial=True)
    ver.matcher.chunk_rows = 8  # several chunks per run, and runs shorter than a chunk
    limit = torch.full((query.shape[1],), 3, dtype=torch.long)
    for a in range(14, 60, 9):
        limit[a : a + 4] = 2
    out = ver(emb, scale_limit=limit).match
    full, two = ver(emb).match, ver(emb[:2]).match
    lim2 = limit == 2
    lim2[:14] = False  # before the first full window every frame has the short hierarchy anyway
    assert torch.equal(out.index[lim2], two.index[lim2])
    torch.testing.assert_close(out.cost[lim2], two.cost[lim2], rtol=1e-12, atol=1e-12)
    keep = (limit == 3) & torch.isfinite(full.cost)
    assert torch.equal(out.index[keep], full.index[keep])
    torch.testing.assert_close(out.cost[keep], full.cost[keep], rtol=1e-12, atol=1e-12)


def _same_verification(a, b):
    """Two MultiScaleMatch results agree: answers, confidences and every scale's hypotheses."""
    close = lambda x, y: torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)  # noqa: E731
    assert torch.equal(a.match.index, b.match.index)
    close(a.match.cost, b.match.cost)
    assert len(a.per_scale) == len(b.per_scale)
    for pa, pb in zip(a.per_scale, b.per_scale):
        assert torch.equal(pa.ref_start, pb.ref_start) and torch.equal(pa.head, pb.head)
        close(pa.cost, pb.cost)
        assert torch.equal(pa.match.index, pb.match.index)


@pytest.mark.parametrize("mode,partial,calibration", [
    ("fused", True, "absent_zero"), ("fused", True, "group_zscore"), ("paper", True, "absent_zero"),
    ("paper", False, "absent_zero"), ("coherence", True, "absent_zero"), ("fused", False, "absent_zero"),
])
@pytest.mark.parametrize("anchor", ["end", "center"])
def test_alternative_limit_answers_as_verifying_again_with_the_limit(mode, partial, calibration, anchor):
    """One pass with alternative_limit, then with_scale_limit = forward with scale_limit, for any limit pattern."""
    query, ref = small_problem(seed=11, n=70)
    sizes = (3, 6, 12, 18)
    emb = [ScaleEmbeddings(s, query, ref) for s in sizes]
    ver = verifier(mode=mode, partial=partial, partial_confidence=calibration,
                   matcher=SequenceMatcher(anchor=anchor, chunk_rows=8))
    g = torch.Generator().manual_seed(2)
    limit = torch.where(torch.rand(query.shape[1], generator=g) < 0.5, 2, 4).long()
    limit[30:45] = 2  # a long run too
    cap = torch.full((query.shape[1],), 4, dtype=torch.long)
    cap[50:60] = 3  # fewer scales compared at some frames (max_scales): absent, not a smaller hierarchy
    for kwargs in ({}, {"max_scales": cap}):
        once = ver(emb, alternative_limit=2, **kwargs)
        _same_verification(once, ver(emb, **kwargs))  # the primary answers are unchanged
        again = ver(emb, scale_limit=limit, **kwargs)
        _same_verification(ver.with_scale_limit(once, emb, limit), again)
        # the limit matters here: the long scales go unused where it holds, and fused confidences move
        assert (again.per_scale[2].ref_start == -1).sum() > (once.per_scale[2].ref_start == -1).sum()
        if mode == "fused":
            both = torch.isfinite(again.match.cost) & torch.isfinite(once.match.cost)
            assert not torch.allclose(again.match.cost[both], once.match.cost[both])
        # no limit anywhere: the full answers
        _same_verification(ver.with_scale_limit(once, emb, torch.full_like(limit, 9)), ver(emb, **kwargs))


def test_alternative_limit_with_scales_left_out_of_the_hierarchy():
    """Hypotheses too short for the longest window pass fewer scales than the hierarchy holds."""
    query, ref = small_problem(seed=12, n=60)
    hierarchy = [3, 6, 12, 24]
    emb = [ScaleEmbeddings(s, query, ref) for s in hierarchy[:3]]
    ver = verifier(mode="fused", partial=True)
    limit = torch.full((query.shape[1],), 4, dtype=torch.long)
    limit[::3] = 2
    once = ver(emb, hierarchy_sizes=hierarchy, alternative_limit=2)
    _same_verification(ver.with_scale_limit(once, emb, limit),
                       ver(emb, hierarchy_sizes=hierarchy, scale_limit=limit))


def test_alternative_limit_errors():
    query, ref = small_problem(seed=13, n=40)
    emb = [ScaleEmbeddings(s, query, ref) for s in (3, 6, 12)]
    ver = verifier(mode="fused", partial=True)
    limit = torch.full((query.shape[1],), 2, dtype=torch.long)
    for bad in (0, 3, 2.0):
        with pytest.raises(ValueError, match="alternative_limit must be"):
            ver(emb, alternative_limit=bad)
    with pytest.raises(ValueError, match="without scale_limit"):
        ver(emb, alternative_limit=2, scale_limit=limit)
    with pytest.raises(ValueError, match="needs a result verified with alternative_limit"):
        ver.with_scale_limit(ver(emb), emb, limit)
    once = ver(emb, alternative_limit=2)
    with pytest.raises(ValueError, match=r"scale_limit holds \[1\]"):
        ver.with_scale_limit(once, emb, torch.ones_like(limit))
    with pytest.raises(ValueError, match="scale_limit must be"):
        ver.with_scale_limit(once, emb, limit[:-1])


def test_scale_frames_false_keeps_every_answer_and_hypothesis():
    """Without the per-scale frame matches the answers and each scale's window hypotheses are the same."""
    query, ref = small_problem(seed=14, n=40)
    emb = [ScaleEmbeddings(s, query, ref) for s in (3, 6, 12)]
    ver = verifier(mode="fused", partial=True)
    for last in (False, True):
        full, lean = ver(emb, last_window_only=last), ver(emb, last_window_only=last, scale_frames=False)
        assert torch.equal(full.match.index, lean.match.index) and torch.equal(full.match.cost, lean.match.cost)
        for a, b in zip(full.per_scale, lean.per_scale):
            assert b.match is None and a.match is not None
            assert torch.equal(a.ref_start, b.ref_start) and torch.equal(a.cost, b.cost)
            assert torch.equal(a.head, b.head) and torch.equal(a.window_start, b.window_start)
