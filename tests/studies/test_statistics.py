"""Bootstrap intervals, paired bootstrap tests and McNemar's test."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mspr_torch.studies import (
    bootstrap_indices,
    mcnemar_test,
    paired_bootstrap_test,
    percentile_interval,
    point_metrics,
    resample_metrics,
)
from tests.studies.fake_outcomes import synthetic_outcomes, worse_copy


def test_bootstrap_interval_contains_the_estimate_and_shrinks_with_more_queries():
    widths = {}
    for n in (100, 1600):
        o = synthetic_outcomes(n, p_correct=0.7, separation=0.5, seed=n)
        ms = resample_metrics([o], bootstrap_indices(n, 300, seed=1))
        assert ms.r100p == pytest.approx(point_metrics(o).r100p)
        r100 = percentile_interval(ms.r100p, ms.r100p_samples)
        area = percentile_interval(ms.auc, ms.auc_samples)
        assert r100.lo <= r100.value <= r100.hi
        assert area.lo <= area.value <= area.hi
        assert 0.1 < r100.value < 0.6  # the data are not degenerate (R@100P neither 0 nor 1)
        widths[n] = (r100.hi - r100.lo, area.hi - area.lo)
    # 16x the queries: about a quarter of the width; require at least a halving
    assert widths[1600][0] < 0.5 * widths[100][0]
    assert widths[1600][1] < 0.5 * widths[100][1]


def test_paired_test_p_values_by_hand():
    t = paired_bootstrap_test(1.0, np.array([1.0, 2.0, 3.0, 4.0]), np.array([2.0, 2.0, 2.0, 2.0]))
    # d = [-1, 0, 1, 2]: P(d <= 0) = 0.5, P(d >= 0) = 0.75
    assert (t.diff, t.p_one_sided, t.p_two_sided) == (1.0, 0.5, 1.0)
    t = paired_bootstrap_test(1.0, np.array([3.0, 3.0, 3.0, 1.0]), np.array([2.0, 2.0, 2.0, 2.0]))
    assert (t.p_one_sided, t.p_two_sided) == (0.25, 0.5)


def test_paired_test_detects_a_clearly_better_method_and_not_identical_ones():
    n = 300
    good = synthetic_outcomes(n, p_correct=0.8, separation=0.3, seed=3)
    bad = worse_copy(good, flip=0.4, seed=4)
    idx = bootstrap_indices(n, 500, seed=0)
    a, b = resample_metrics([good], idx), resample_metrics([bad], idx)
    for metric in ("r100p", "auc"):
        diff = getattr(a, metric) - getattr(b, metric)
        assert diff > 0
        t = paired_bootstrap_test(
            diff, getattr(a, f"{metric}_samples"), getattr(b, f"{metric}_samples")
        )
        assert t.p_one_sided < 0.01 and t.p_two_sided < 0.02, metric
        rev = paired_bootstrap_test(
            -diff, getattr(b, f"{metric}_samples"), getattr(a, f"{metric}_samples")
        )
        assert rev.p_one_sided > 0.99, metric
        same = paired_bootstrap_test(
            0.0, getattr(a, f"{metric}_samples"), getattr(a, f"{metric}_samples")
        )
        assert same.p_one_sided == 1.0 and same.p_two_sided == 1.0


def test_mcnemar_exact_binomial():
    a = torch.tensor([True] * 10 + [False] * 5)
    b = torch.tensor([True] * 2 + [False] * 8 + [False] * 5)
    t = mcnemar_test(a, b)
    assert (t.only_a, t.only_b) == (8, 0)
    assert t.p_value == pytest.approx(2 * 0.5**8)
    assert mcnemar_test(a, a).p_value == 1.0
    b2 = torch.tensor([True] * 9 + [False] * 5 + [True])
    assert mcnemar_test(a, b2).p_value == pytest.approx(1.0)  # one each way
