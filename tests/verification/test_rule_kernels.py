"""The combination rules' vectorised kernels against plain loops over starts."""

import math

import pytest
import torch

from mspr_torch.matching import anchor_offset
from mspr_torch.verification.rules import FusedRule, PaperRule, fused_scores


@pytest.mark.parametrize("rule", [PaperRule(), FusedRule(fine_margin=2), FusedRule(fine_margin=9)])
def test_candidate_union_is_the_union_of_the_ranges(rule):
    g = torch.Generator().manual_seed(rule.fine_margin)
    for _ in range(300):
        n_starts = int(torch.randint(1, 80, (1,), generator=g))
        sizes = sorted(torch.randint(1, 40, (int(torch.randint(2, 6, (1,), generator=g)),), generator=g).tolist())
        k = int(torch.randint(1, 7, (1,), generator=g))
        hyp = torch.randint(-50, n_starts + 50, (len(sizes), k), generator=g)  # ranges off either end too
        want = torch.zeros(k, n_starts, dtype=torch.bool)
        for c in range(1, len(sizes)):  # the paper's range of each coarse scale, start by start
            for w in range(k):
                lo = int(hyp[c, w]) - rule.fine_margin
                hi = int(hyp[c, w]) + sizes[c] - sizes[0] + rule.fine_margin
                for p in range(max(lo, 0), min(hi, n_starts - 1) + 1):
                    want[w, p] = True
        assert torch.equal(rule.candidate_union(n_starts, hyp, sizes), want)
        assert torch.equal(rule.candidate_ranges(n_starts, hyp, sizes).any(0), want)


@pytest.mark.parametrize("anchor", ["end", "center"])
def test_fused_scores_equal_a_loop_over_starts(anchor):
    g = torch.Generator().manual_seed(3)
    n_ref, sizes, k = 70, [3, 6, 12, 48], 5
    alpha = [anchor_offset(s, anchor) for s in sizes]
    rows = [torch.randn(k, n_ref - s + 1, generator=g) for s in sizes]
    weights = [0.1, 0.2, 0.3, 0.4]
    got = fused_scores(rows, alpha, weights)
    want = torch.empty_like(got)
    for w in range(k):
        for p in range(got.shape[1]):
            total = rows[0][w, p] * weights[0]
            for row, a, wt in zip(rows[1:], alpha[1:], weights[1:]):
                q = p + alpha[0] - a  # the coarse start aligned with fine start p
                total = total + wt * (row[w, q] if 0 <= q < row.shape[1] else torch.tensor(math.inf))
            want[w, p] = total
    assert torch.isinf(want).any() and torch.isfinite(want).any()  # both cases are exercised
    assert torch.equal(got, want)  # the same float32 operations in the same order


@pytest.mark.parametrize("rule", [PaperRule(), PaperRule(fine_margin=5)])
def test_candidate_minima_equal_the_masked_minimum(rule):
    """The paper's candidate minima read off each range's starts equal the minimum of the fine
    costs masked to the range (the same start on ties, 0 where the range has no finite cost)."""
    g = torch.Generator().manual_seed(11 + rule.fine_margin)
    for trial in range(300):
        n_starts = int(torch.randint(1, 70, (1,), generator=g))
        sizes = sorted(torch.randint(1, 30, (int(torch.randint(2, 6, (1,), generator=g)),), generator=g).tolist())
        k = int(torch.randint(1, 9, (1,), generator=g))
        hyp = torch.randint(-40, n_starts + 40, (len(sizes), k), generator=g)
        fine = torch.randint(0, 6, (k, n_starts), generator=g).float()  # small integers: many ties
        if trial % 3 == 0:
            fine[torch.rand(k, n_starts, generator=g) < 0.3] = math.inf
        masked = torch.where(rule.candidate_ranges(n_starts, hyp, sizes), fine[None], math.inf)
        want_cost, want_start = masked.min(dim=2)
        start, cost = rule.candidate_minima(fine, hyp, sizes)
        assert torch.equal(cost, want_cost)
        assert torch.equal(start, want_start)
