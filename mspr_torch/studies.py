"""Parameter studies: bootstrap intervals over query frames and paired tests between settings.

Chen, Jacobson, Milford et al. (2016, §5.2) vary the number of scales (1 to 6) and the
ratio between successive scales (2^(1/4) to 2^(5/4)) and compare each setting with a
single scale. A setting is one run of the pipeline; this module turns the per-query
rows of the runs (``matches.csv``) into point estimates, percentile bootstrap
intervals and paired tests. It is pure numpy/torch (no Hydra, no matplotlib); the
driver is ``benchmarks/param_study.py`` and the reading guide ``docs/parameter_studies.md``.

Statistics, all over the Q query frames of one route pair:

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

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mspr_torch.eval.curves import precision_recall_curve
from mspr_torch.files import atomic_open
from mspr_torch.eval.metrics import auc, correct_matches, recall_at_100p
from mspr_torch.match import Match
from mspr_torch.scales import make_scales

#: Scaling ratios are 2 ** (k / RATIO_ROOT) for integer exponents k (the paper: k = 1..5).
RATIO_ROOT = 4

#: Columns of ``study.csv``, in order.
STUDY_COLUMNS = (
    "count",
    "ratio",
    "sizes",
    "method",
    "r100p",
    "r100p_lo",
    "r100p_hi",
    "auc",
    "auc_lo",
    "auc_hi",
    "p_r100p",
    "p_auc",
    "n_queries",
    "ratio_k",
    "p_r100p_two_sided",
    "p_auc_two_sided",
    "r1",
    "p_mcnemar_r1",
    "n_seeds",
    "r100p_sd_seeds",
    "auc_sd_seeds",
    "status",
)


@dataclass(frozen=True)
class StudySetting:
    """One cell of the study grid: ``count`` scales, ratio ``2 ** (ratio_k / 4)``.

    Attributes:
        count: number of scales.
        ratio_k: exponent k of the ratio 2^(k/4).
        sizes: the scale sizes, smallest first (``make_scales``; rounded in frames).
    """

    count: int
    ratio_k: int
    sizes: tuple[float, ...]

    @property
    def ratio(self) -> float:
        """The ratio between successive scales, ``2 ** (ratio_k / 4)``."""
        return ratio_from_exponent(self.ratio_k)

    @property
    def label(self) -> str:
        """``"2^(k/4)"``."""
        return f"2^({self.ratio_k}/{RATIO_ROOT})"


def ratio_from_exponent(k: int) -> float:
    """``2 ** (k / 4)``, the ratio of exponent k."""
    return 2.0 ** (k / RATIO_ROOT)


def study_settings(
    counts: Sequence[int],
    ratio_ks: Sequence[int],
    *,
    smallest: float = 6,
    offsets: int = 4,
    unit: str = "frames",
) -> list[StudySetting]:
    """The grid counts x ratios, count-major, with the sizes ``make_scales`` gives.

    Args:
        counts: numbers of scales, each >= 1.
        ratio_ks: ratio exponents k (ratio 2^(k/4)), each >= 1.
        smallest: size of the smallest scale (conf/scales/paper.yaml: 6 frames).
        offsets: offset tilings per scale (only validated here).
        unit: ``"frames"`` or ``"metres"``.

    Returns:
        ``len(counts) * len(ratio_ks)`` settings. Every count-1 setting has the same sizes.
    """
    if not counts or not ratio_ks:
        raise ValueError(
            f"counts and ratio_ks must be non-empty, got {list(counts)} and {list(ratio_ks)}"
        )
    out = []
    for count in counts:
        for k in ratio_ks:
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
                raise ValueError(
                    f"ratio exponents must be ints >= 1 (ratio 2^(k/4) > 1), got {k!r}"
                )
            scales = make_scales(smallest, ratio_from_exponent(int(k)), int(count), offsets, unit)
            out.append(StudySetting(int(count), int(k), tuple(s.size for s in scales)))
    return out


def infeasible_reason(
    setting: StudySetting, route_length: float, unit: str = "frames"
) -> str | None:
    """Why a setting cannot run on a route of ``route_length``, or None when it can.

    Args:
        setting: the setting.
        route_length: length of the shorter traverse, in the unit of the sizes.
        unit: ``"frames"`` or ``"metres"``, for the message.

    Returns:
        ``"n/a (longest scale S > route length L frames)"`` or None.
    """
    longest = max(setting.sizes)
    if longest > route_length:
        return f"n/a (longest scale {longest:g} > route length {route_length:g} {unit})"
    return None


@dataclass(frozen=True)
class QueryOutcomes:
    """Per-query outcome of one method in one run (the rows of ``matches.csv``).

    Attributes:
        cost: (Q,) float64 cost of each hypothesis; +inf where unanswered.
        correct: (Q,) bool, answered and in the frame's ground-truth set.
        has_ground_truth: (Q,) bool, the frame has a non-empty ground-truth set.
    """

    cost: torch.Tensor
    correct: torch.Tensor
    has_ground_truth: torch.Tensor

    def __post_init__(self) -> None:
        cost, correct, has_gt = self.cost, self.correct, self.has_ground_truth
        if not (isinstance(cost, torch.Tensor) and cost.ndim == 1 and cost.is_floating_point()):
            raise ValueError(
                f"QueryOutcomes.cost must be a (Q,) float tensor, got {_describe(cost)}"
            )
        for name, t in (("correct", correct), ("has_ground_truth", has_gt)):
            if not (
                isinstance(t, torch.Tensor) and t.dtype == torch.bool and t.shape == cost.shape
            ):
                raise ValueError(
                    f"QueryOutcomes.{name} must be a {tuple(cost.shape)} bool tensor, "
                    f"got {_describe(t)}"
                )
        if torch.isnan(cost).any():
            raise ValueError("QueryOutcomes.cost contains NaN; use +inf for unanswered frames")
        bad = correct & ~(torch.isfinite(cost) & has_gt)
        if bad.any():
            rows = torch.nonzero(bad).flatten()[:5].tolist()
            raise ValueError(
                f"QueryOutcomes: query frames {rows} are marked correct but are unanswered "
                f"or have no ground truth"
            )

    @property
    def n_queries(self) -> int:
        """Q."""
        return int(self.cost.numel())

    def take(self, index: torch.Tensor) -> QueryOutcomes:
        """The outcomes of the query frames ``index`` (repeats allowed), e.g. a resample."""
        return QueryOutcomes(self.cost[index], self.correct[index], self.has_ground_truth[index])


def outcomes_from_match(match: Match, ground_truth: torch.Tensor) -> QueryOutcomes:
    """QueryOutcomes of a Match against a (Q, R) bool ground truth."""
    correct = correct_matches(match, ground_truth)
    cost = torch.where(match.index.cpu() >= 0, match.cost.detach().cpu().double(), math.inf)
    return QueryOutcomes(cost, correct, ground_truth.detach().cpu().any(dim=1))


def read_matches_csv(
    path: str | Path, has_ground_truth: torch.Tensor, methods: Sequence[str] | None = None
) -> dict[str, QueryOutcomes]:
    """Per-method QueryOutcomes from a run's ``matches.csv``.

    Args:
        path: the CSV (columns method, query, reference, cost, correct).
        has_ground_truth: (Q,) bool, which query frames have ground truth
            (``pair.ground_truth.any(dim=1)``); the CSV does not say.
        methods: methods to keep (all when None); each must be in the file.

    Returns:
        Per method its QueryOutcomes, in file order.
    """
    has_gt = torch.as_tensor(has_ground_truth).cpu()
    if has_gt.dtype != torch.bool or has_gt.ndim != 1:
        raise ValueError(f"has_ground_truth must be a (Q,) bool tensor, got {_describe(has_gt)}")
    rows: dict[str, tuple[list[int], list[float], list[bool]]] = {}
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        for rec in reader:
            name = rec["method"]
            if methods is not None and name not in methods:
                continue
            q, c, ok = rows.setdefault(name, ([], [], []))
            q.append(int(rec["query"]))
            c.append(math.inf if int(rec["reference"]) < 0 else float(rec["cost"]))
            ok.append(rec["correct"] == "1")
    missing = [m for m in (methods or ()) if m not in rows]
    if missing:
        raise ValueError(f"{path}: no rows for methods {missing}; it has {sorted(rows)}")
    out = {}
    n_q = has_gt.numel()
    for name, (q, c, ok) in rows.items():
        if q != list(range(n_q)):
            raise ValueError(
                f"{path}: method {name!r} must have one row per query frame 0..{n_q - 1} in order "
                f"(the ground truth has Q={n_q}), got {len(q)} rows"
            )
        out[name] = QueryOutcomes(
            torch.tensor(c, dtype=torch.float64), torch.tensor(ok, dtype=torch.bool), has_gt
        )
    return out


@dataclass(frozen=True)
class PointMetrics:
    """R@100P, AUC and R@1 of one method (definitions: docs/metrics.md)."""

    r100p: float
    auc: float
    r1: float


def point_metrics(outcomes: QueryOutcomes) -> PointMetrics:
    """R@100P, AUC and R@1 via :mod:`mspr_torch.eval`; NaN when no frame has ground truth."""
    n_gt = int(outcomes.has_ground_truth.sum())
    if n_gt == 0:
        return PointMetrics(math.nan, math.nan, math.nan)
    answered = torch.isfinite(outcomes.cost)
    curve = precision_recall_curve(outcomes.cost[answered], outcomes.correct[answered], n_gt)
    return PointMetrics(recall_at_100p(curve), auc(curve), float(outcomes.correct.sum()) / n_gt)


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


#: Per setting (keyed by its sizes): per seed, per method its outcomes; or why it was skipped.
StudyResults = Mapping[tuple[float, ...], "Mapping[int, Mapping[str, QueryOutcomes]] | str"]


@dataclass(frozen=True)
class StudyRow:
    """One row of ``study.csv``: one method in one setting (metrics NaN when skipped).

    Attributes follow :data:`STUDY_COLUMNS`; p-values compare with the baseline (NaN for
    the baseline itself and for skipped settings).
    """

    count: int
    ratio: float
    ratio_k: int
    sizes: tuple[float, ...]
    method: str
    status: str
    r100p: float = math.nan
    r100p_lo: float = math.nan
    r100p_hi: float = math.nan
    auc: float = math.nan
    auc_lo: float = math.nan
    auc_hi: float = math.nan
    p_r100p: float = math.nan
    p_auc: float = math.nan
    p_r100p_two_sided: float = math.nan
    p_auc_two_sided: float = math.nan
    r1: float = math.nan
    p_mcnemar_r1: float = math.nan
    n_queries: int = 0
    n_seeds: int = 0
    r100p_sd_seeds: float = math.nan
    auc_sd_seeds: float = math.nan

    @property
    def ok(self) -> bool:
        """The setting ran."""
        return self.status == "ok"

    def csv_row(self) -> list[str]:
        """Values in :data:`STUDY_COLUMNS` order; NaN as an empty cell, sizes as ``6;12;24``."""
        out = []
        for col in STUDY_COLUMNS:
            v = getattr(self, col)
            if col == "sizes":
                out.append(";".join(f"{s:g}" for s in v))
            elif isinstance(v, float):
                out.append("" if math.isnan(v) else repr(v))
            else:
                out.append(str(v))
        return out


def aggregate_study(
    settings: Sequence[StudySetting],
    results: StudyResults,
    *,
    methods: Sequence[str],
    baseline_sizes: tuple[float, ...],
    baseline_method: str = "single_scale",
    n_resamples: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> list[StudyRow]:
    """Rows of the study table: per setting and method, intervals and tests against the baseline.

    Args:
        settings: the grid (:func:`study_settings`).
        results: per setting's sizes, per seed, per method its QueryOutcomes; or a string
            saying why the setting was skipped (e.g. :func:`infeasible_reason`).
        methods: methods to report, e.g. ``("multi_scale", "multi_scale_paper", "single_scale")``.
        baseline_sizes: sizes of the baseline run (the count-1 setting: the smallest scale).
        baseline_method: its method (``single_scale``: Algorithm 1 at the smallest scale).
        n_resamples: B bootstrap resamples of the query frames.
        level: interval coverage.
        seed: bootstrap generator seed.

    Returns:
        ``len(settings) * len(methods)`` rows in grid order.
    """
    ran = {k: v for k, v in results.items() if not isinstance(v, str)}
    n_q = _common_n_queries(ran)
    indices = bootstrap_indices(n_q, n_resamples, seed) if n_q else None
    cache: dict[tuple[tuple[float, ...], str], MetricSamples] = {}

    def samples(sizes: tuple[float, ...], method: str) -> MetricSamples:
        if (sizes, method) not in cache:
            per_seed = ran[sizes]
            cache[sizes, method] = resample_metrics(
                [per_seed[s][method] for s in sorted(per_seed)], indices
            )
        return cache[sizes, method]

    base = ran.get(tuple(baseline_sizes))
    base_seeds = None if base is None else sorted(base)
    rows = []
    for st in settings:
        res = results.get(st.sizes)
        for method in methods:
            head = dict(
                count=st.count, ratio=st.ratio, ratio_k=st.ratio_k, sizes=st.sizes, method=method
            )
            if res is None:
                rows.append(StudyRow(**head, status="n/a (not run)"))
                continue
            if isinstance(res, str):
                rows.append(StudyRow(**head, status=res))
                continue
            seeds = sorted(res)
            missing = [s for s in seeds if method not in res[s]]
            if missing:
                raise ValueError(f"setting {st.sizes}: no {method!r} outcomes for seeds {missing}")
            ms = samples(st.sizes, method)
            r100, area = (
                percentile_interval(ms.r100p, ms.r100p_samples, level),
                percentile_interval(ms.auc, ms.auc_samples, level),
            )
            tests = {}
            is_base = st.sizes == tuple(baseline_sizes) and method == baseline_method
            if base is not None and not is_base:
                if seeds != base_seeds:
                    raise ValueError(
                        f"setting {st.sizes} ran seeds {seeds} but the baseline ran {base_seeds}; "
                        f"the paired test needs the same seeds"
                    )
                bs = samples(tuple(baseline_sizes), baseline_method)
                t_r = paired_bootstrap_test(ms.r100p - bs.r100p, ms.r100p_samples, bs.r100p_samples)
                t_a = paired_bootstrap_test(ms.auc - bs.auc, ms.auc_samples, bs.auc_samples)
                tests = dict(
                    p_r100p=t_r.p_one_sided,
                    p_auc=t_a.p_one_sided,
                    p_r100p_two_sided=t_r.p_two_sided,
                    p_auc_two_sided=t_a.p_two_sided,
                )
                if len(seeds) == 1:
                    s = seeds[0]
                    tests["p_mcnemar_r1"] = mcnemar_test(
                        res[s][method].correct, base[s][baseline_method].correct
                    ).p_value
            sd = len(seeds) > 1
            rows.append(
                StudyRow(
                    **head,
                    status="ok",
                    r100p=r100.value,
                    r100p_lo=r100.lo,
                    r100p_hi=r100.hi,
                    auc=area.value,
                    auc_lo=area.lo,
                    auc_hi=area.hi,
                    r1=ms.r1,
                    n_queries=n_q,
                    n_seeds=len(seeds),
                    r100p_sd_seeds=float(np.std(ms.r100p_seeds, ddof=1)) if sd else math.nan,
                    auc_sd_seeds=float(np.std(ms.auc_seeds, ddof=1)) if sd else math.nan,
                    **tests,
                )
            )
    return rows


def write_study_csv(path: str | Path, rows: Sequence[StudyRow]) -> Path:
    """Write ``study.csv`` (columns :data:`STUDY_COLUMNS`) atomically."""
    with atomic_open(path, "w") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(STUDY_COLUMNS)
        for row in rows:
            writer.writerow(row.csv_row())
    return Path(path)


def format_study_markdown(
    rows: Sequence[StudyRow],
    *,
    title: str,
    baseline: str,
    n_resamples: int,
    level: float = 0.95,
    pivot_method: str = "multi_scale",
    alpha: float = 0.05,
) -> str:
    """The study as markdown: count x ratio grids of ``pivot_method``, then every row.

    Args:
        rows: from :func:`aggregate_study`.
        title: heading (dataset, traverses, features).
        baseline: how the baseline is described, e.g. ``"single_scale, sizes [6]"``.
        n_resamples: B, for the legend.
        level: interval coverage, for the legend.
        pivot_method: the method shown in the grids.
        alpha: one-sided p below which a grid cell is starred.
    """
    pct = f"{100 * level:g} %"
    lines = [
        f"# {title}",
        "",
        (
            f"Point estimate [{pct} percentile bootstrap interval over query frames, "
            f"B = {n_resamples}]. p: paired bootstrap, one-sided, fraction of resamples where "
            f"the setting is not better than the baseline ({baseline}); `*` marks "
            f"p < {alpha:g}, `<1/B` means no such resample. Count-1 rows are the same run "
            "for every ratio."
        ),
        "",
    ]
    ks = sorted({r.ratio_k for r in rows})
    counts = sorted({r.count for r in rows})
    grid = {(r.count, r.ratio_k): r for r in rows if r.method == pivot_method}
    for metric, label in (("r100p", "R@100P"), ("auc", "AUC")):
        lines += [f"## {label}, {pivot_method}", ""]
        lines.append(
            "| scales | "
            + " | ".join(f"ratio 2^({k}/{RATIO_ROOT}) = {ratio_from_exponent(k):.3f}" for k in ks)
            + " |"
        )
        lines.append("|---:|" + "---:|" * len(ks))
        for c in counts:
            cells = []
            for k in ks:
                r = grid.get((c, k))
                if r is None:
                    cells.append("")
                elif not r.ok:
                    cells.append(r.status)
                else:
                    p = getattr(r, f"p_{metric}")
                    star = "*" if not math.isnan(p) and p < alpha else ""
                    sizes = ",".join(f"{s:g}" for s in r.sizes)
                    cells.append(
                        f"{_f(getattr(r, metric))}{star} [{_f(getattr(r, metric + '_lo'))}, "
                        f"{_f(getattr(r, metric + '_hi'))}] ({sizes})"
                    )
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## All settings and methods", ""]
    head = [
        "scales",
        "ratio",
        "sizes",
        "method",
        "R@100P",
        f"{pct} CI",
        "p",
        "AUC",
        f"{pct} CI",
        "p",
        "R@1",
        "p McNemar",
        "status",
    ]
    lines.append("| " + " | ".join(head) + " |")
    lines.append(
        "|"
        + "|".join("---:" if h not in ("sizes", "method", "status") else ":---" for h in head)
        + "|"
    )
    for r in rows:
        sizes = ",".join(f"{s:g}" for s in r.sizes)
        if not r.ok:
            cells = [str(r.count), f"{r.ratio:.3f}", sizes, r.method] + [""] * 8 + [r.status]
        else:
            cells = [
                str(r.count),
                f"{r.ratio:.3f}",
                sizes,
                r.method,
                _f(r.r100p),
                f"[{_f(r.r100p_lo)}, {_f(r.r100p_hi)}]",
                _p(r.p_r100p, n_resamples),
                _f(r.auc),
                f"[{_f(r.auc_lo)}, {_f(r.auc_hi)}]",
                _p(r.p_auc, n_resamples),
                _f(r.r1),
                _p(r.p_mcnemar_r1, None),
                "ok",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _common_n_queries(ran: Mapping) -> int:
    sizes = {
        o.n_queries
        for per_seed in ran.values()
        for per_method in per_seed.values()
        for o in per_method.values()
    }
    if len(sizes) > 1:
        raise ValueError(f"runs of one study must share the query frames, got Q = {sorted(sizes)}")
    return sizes.pop() if sizes else 0


def _f(v: float) -> str:
    return "-" if v is None or math.isnan(v) else f"{v:.3f}"


def _p(p: float, n_resamples: int | None) -> str:
    if math.isnan(p):
        return "-"
    if p == 0 and n_resamples:
        return "<1/B"
    return f"{p:.1e}" if 0 < p < 0.001 else f"{p:.3f}"


def _describe(t: object) -> str:
    if isinstance(t, torch.Tensor):
        return f"{t.dtype} {tuple(t.shape)}"
    return type(t).__name__
