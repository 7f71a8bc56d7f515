"""Per-query outcomes of one method in one run, and their point metrics.

A study compares runs through their exported per-query rows (``matches.csv``): for
each query frame the cost of its hypothesis, whether it is correct, and whether the
frame has ground truth at all. Everything the statistics need follows from these
three vectors; the metrics are recomputed with :mod:`mspr_torch.eval`, so they equal
those of the run's ``metrics.json``.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from mspr_torch.eval.curves import sweep_precision_recall
from mspr_torch.eval.metrics import auc, correct_matches, recall_at_100p
from mspr_torch.match import Match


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
    curve = sweep_precision_recall(outcomes.cost[answered], outcomes.correct[answered], n_gt)
    return PointMetrics(recall_at_100p(curve), auc(curve), float(outcomes.correct.sum()) / n_gt)


def _describe(t: object) -> str:
    if isinstance(t, torch.Tensor):
        return f"{t.dtype} {tuple(t.shape)}"
    return type(t).__name__
