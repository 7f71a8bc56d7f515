"""Bootstrap intervals over query frames and paired tests between two methods or settings.

All statistics are over the Q query frames of one route pair:

- **Bootstrap interval**: draw B resamples of the Q query frames with replacement (the
  same B index vectors for every setting and method), recompute R@100P and AUC on each
  with :mod:`mspr_torch.eval` (duplicated frames tie on cost and are accepted
  together), and take the ``(1 - level) / 2`` and ``(1 + level) / 2`` percentiles.
  With several seeds the statistic is the mean over seeds, resampled with the same
  query indices for every seed.
- **Paired bootstrap test**: on the same resamples, ``d_b = metric(setting) -
  metric(baseline)``. One-sided p = fraction of resamples with ``d_b <= 0`` (evidence
  that the setting is better); two-sided p = ``min(1, 2 * min(P(d <= 0), P(d >= 0)))``.
  A p of 0 means "below 1 / B". Identical methods give p = 1 in both.
- **McNemar's test** at R@1 (no threshold): exact two-sided binomial test
  (``scipy.stats.binomtest``, p = 0.5) on the query frames where exactly one of the two
  methods is correct.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mspr_torch.studies.outcomes import QueryOutcomes, point_metrics


def bootstrap_indices(n_queries: int, n_resamples: int, seed: int = 0) -> torch.Tensor:
    """B resamples of the Q query frames with replacement.

    Args:
        n_queries: Q >= 1.
        n_resamples: B >= 1.
        seed: generator seed (the same seed gives the same resamples).

    Returns:
        (B, Q) long query indices.
    """
    if n_queries < 1 or n_resamples < 1:
        raise ValueError(
            f"n_queries and n_resamples must be >= 1, got {n_queries} and {n_resamples}"
        )
    gen = torch.Generator().manual_seed(int(seed))
    return torch.randint(0, int(n_queries), (int(n_resamples), int(n_queries)), generator=gen)


@dataclass(frozen=True)
class MetricSamples:
    """A statistic on the full sample and on each bootstrap resample, mean over seeds.

    Attributes:
        r100p: point R@100P (mean over seeds). auc: point AUC. r1: point R@1.
        r100p_samples: (B,) float64 R@100P of each resample (NaN if undefined).
        auc_samples: (B,) float64 AUC of each resample.
        r100p_seeds: (n_seeds,) per-seed point R@100P. auc_seeds: per-seed point AUC.
    """

    r100p: float
    auc: float
    r1: float
    r100p_samples: np.ndarray
    auc_samples: np.ndarray
    r100p_seeds: np.ndarray
    auc_seeds: np.ndarray


def resample_metrics(runs: Sequence[QueryOutcomes], indices: torch.Tensor) -> MetricSamples:
    """Point and bootstrap R@100P and AUC of one method, averaged over its seeds.

    Args:
        runs: the method's outcomes, one per seed, all over the same Q query frames.
        indices: (B, Q) resamples from :func:`bootstrap_indices`; each seed uses the same.

    Returns:
        The MetricSamples.
    """
    if not runs:
        raise ValueError("runs must hold at least one seed's QueryOutcomes")
    n_q = runs[0].n_queries
    if any(r.n_queries != n_q for r in runs):
        raise ValueError(
            f"every seed must have the same query frames, got Q={[r.n_queries for r in runs]}"
        )
    if indices.ndim != 2 or indices.shape[1] != n_q:
        raise ValueError(f"indices must be (B, Q={n_q}), got {tuple(indices.shape)}")
    points = [point_metrics(r) for r in runs]
    r100 = np.empty((len(runs), indices.shape[0]))
    area = np.empty_like(r100)
    for s, run in enumerate(runs):
        for b, idx in enumerate(indices):
            m = point_metrics(run.take(idx))
            r100[s, b], area[s, b] = m.r100p, m.auc
    r100p_seeds = np.array([p.r100p for p in points])
    auc_seeds = np.array([p.auc for p in points])
    return MetricSamples(
        r100p=float(r100p_seeds.mean()),
        auc=float(auc_seeds.mean()),
        r1=float(np.mean([p.r1 for p in points])),
        r100p_samples=r100.mean(axis=0),
        auc_samples=area.mean(axis=0),
        r100p_seeds=r100p_seeds,
        auc_seeds=auc_seeds,
    )


@dataclass(frozen=True)
class Interval:
    """A point estimate and its bootstrap percentile interval."""

    value: float
    lo: float
    hi: float


def percentile_interval(value: float, samples: np.ndarray, level: float = 0.95) -> Interval:
    """Percentile bootstrap interval of ``level`` around ``value`` (NaN samples ignored).

    Args:
        value: the estimate on the full sample.
        samples: (B,) the estimate on each resample.
        level: coverage in (0, 1), e.g. 0.95.
    """
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    samples = np.asarray(samples, dtype=np.float64)
    samples = samples[~np.isnan(samples)]
    if samples.size == 0:
        return Interval(value, math.nan, math.nan)
    lo, hi = np.quantile(samples, [(1 - level) / 2, (1 + level) / 2])
    return Interval(float(value), float(lo), float(hi))


@dataclass(frozen=True)
class PairedTest:
    """Paired bootstrap test of ``metric(a) - metric(b)``.

    Attributes:
        diff: the difference on the full sample.
        p_one_sided: fraction of resamples with difference <= 0 (small: a is better).
        p_two_sided: ``min(1, 2 * min(P(d <= 0), P(d >= 0)))``.
    """

    diff: float
    p_one_sided: float
    p_two_sided: float


def paired_bootstrap_test(diff: float, samples_a: np.ndarray, samples_b: np.ndarray) -> PairedTest:
    """Paired bootstrap test from two methods' metrics on the same resamples.

    Args:
        diff: ``metric(a) - metric(b)`` on the full sample.
        samples_a: (B,) metric of a on each resample. samples_b: (B,) of b on the same ones.

    Returns:
        The PairedTest (NaN p-values when no resample is defined).
    """
    a, b = np.asarray(samples_a, dtype=np.float64), np.asarray(samples_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(
            f"samples_a and samples_b must be (B,) of one shape, got {a.shape} and {b.shape}"
        )
    d = a - b
    d = d[~np.isnan(d)]
    if d.size == 0:
        return PairedTest(float(diff), math.nan, math.nan)
    le, ge = float(np.mean(d <= 0)), float(np.mean(d >= 0))
    return PairedTest(float(diff), le, min(1.0, 2 * min(le, ge)))


@dataclass(frozen=True)
class McNemarTest:
    """Exact McNemar test on per-query correctness at R@1.

    Attributes:
        only_a: frames a gets right and b wrong. only_b: the reverse.
        p_value: two-sided exact binomial p on the discordant frames (1 when none).
    """

    only_a: int
    only_b: int
    p_value: float


def mcnemar_test(correct_a: torch.Tensor, correct_b: torch.Tensor) -> McNemarTest:
    """McNemar's test on two (Q,) bool correctness vectors of the same query frames."""
    from scipy.stats import binomtest

    a, b = torch.as_tensor(correct_a).bool().cpu(), torch.as_tensor(correct_b).bool().cpu()
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(
            f"correct_a and correct_b must be (Q,) of one shape, "
            f"got {tuple(a.shape)} and {tuple(b.shape)}"
        )
    only_a, only_b = int((a & ~b).sum()), int((b & ~a).sum())
    n = only_a + only_b
    p = 1.0 if n == 0 else float(binomtest(only_a, n, 0.5, alternative="two-sided").pvalue)
    return McNemarTest(only_a, only_b, p)
