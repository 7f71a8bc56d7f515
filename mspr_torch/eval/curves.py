"""Threshold sweeps over single-hypothesis place recognition results.

Each query frame gets at most one hypothesis (a reference frame and a cost, lower
is more confident). Accepting every hypothesis whose cost is at most a threshold
and sweeping that threshold over every distinct cost gives the precision-recall
curve used by Chen, Jacobson, Milford et al. (2014-2016) and the error-recall
curve (localisation error of the accepted matches). The sweeps here
(:func:`sweep_precision_recall`, :func:`sweep_error_recall`) work on the flat arrays
of *answered* query frames; :func:`mspr_torch.eval.metrics.pr_curve` and
:func:`mspr_torch.eval.metrics.error_recall` build them from a
:class:`~mspr_torch.match.Match` and a ground-truth mask. Exact definitions:
``docs/metrics.md``.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class PRCurve:
    """Precision-recall curve of a threshold sweep, T distinct costs plus the start point.

    Point 0 is the start point (threshold -inf, nothing accepted, recall 0,
    precision 1); point i >= 1 accepts every answered frame with cost <= thresholds[i].

    Attributes:
        thresholds: (T + 1,) float64 cost thresholds, increasing; thresholds[0] = -inf.
        precision: (T + 1,) float64, n_correct / n_accepted (1 at the start point).
        recall: (T + 1,) float64, n_correct / (query frames with ground truth); non-decreasing.
        n_accepted: (T + 1,) long, hypotheses accepted at each threshold.
        n_correct: (T + 1,) long, correct hypotheses among them.
    """

    thresholds: torch.Tensor
    precision: torch.Tensor
    recall: torch.Tensor
    n_accepted: torch.Tensor
    n_correct: torch.Tensor

    def __len__(self) -> int:
        return int(self.thresholds.numel())


@dataclass(frozen=True)
class ErrorRecallCurve:
    """Localisation error of the accepted matches against recall, one point per distinct cost.

    There is no start point: nothing is accepted at recall 0. Errors that are
    undefined (see :func:`mspr_torch.eval.metrics.localisation_error`) are left out
    of the statistics; a point whose accepted matches all lack an error is NaN.

    Attributes:
        thresholds: (T,) float64 cost thresholds, increasing.
        recall: (T,) float64, as in :class:`PRCurve` (without its start point).
        precision: (T,) float64, as in :class:`PRCurve` (without its start point).
        mean_error: (T,) float64, mean error of the matches accepted at each threshold.
        median_error: (T,) float64, median error of the same matches.
        unit: ``"m"`` (positions) or ``"frames"``.
    """

    thresholds: torch.Tensor
    recall: torch.Tensor
    precision: torch.Tensor
    mean_error: torch.Tensor
    median_error: torch.Tensor
    unit: str

    def __len__(self) -> int:
        return int(self.thresholds.numel())


def sweep_precision_recall(
    cost: torch.Tensor, correct: torch.Tensor, n_with_ground_truth: int
) -> PRCurve:
    """Sweep a cost threshold over the answered query frames.

    The core of :func:`mspr_torch.eval.metrics.pr_curve`, which takes a Match. Ties
    are accepted together: there is one point per distinct cost.

    Args:
        cost: (A,) finite costs of the A answered query frames; lower = more confident.
        correct: (A,) bool, whether each hypothesis is in its frame's ground-truth set.
        n_with_ground_truth: query frames with a non-empty ground-truth set (the
            recall denominator; includes unanswered frames), >= 1 and >= correct.sum().

    Returns:
        The :class:`PRCurve` (T + 1 points, T = number of distinct costs).
    """
    cost, correct = _check_inputs(cost, correct, n_with_ground_truth)
    thresholds, n_accepted, n_correct = _sweep(cost, correct)
    thresholds = torch.cat([thresholds.new_tensor([-math.inf]), thresholds])
    n_accepted = torch.cat([n_accepted.new_zeros(1), n_accepted])
    n_correct = torch.cat([n_correct.new_zeros(1), n_correct])
    precision = n_correct.double() / n_accepted.clamp(min=1).double()
    precision[0] = 1.0
    recall = n_correct.double() / n_with_ground_truth
    return PRCurve(thresholds, precision, recall, n_accepted, n_correct)


def sweep_error_recall(
    cost: torch.Tensor,
    correct: torch.Tensor,
    error: torch.Tensor,
    n_with_ground_truth: int,
    unit: str,
) -> ErrorRecallCurve:
    """Mean and median localisation error of the accepted matches at every distinct cost.

    The core of :func:`mspr_torch.eval.metrics.error_recall`, which takes a Match.

    Args:
        cost: (A,) finite costs of the answered query frames.
        correct: (A,) bool, whether each hypothesis is correct.
        error: (A,) float localisation error of each hypothesis, NaN where undefined.
        n_with_ground_truth: the recall denominator (see :func:`sweep_precision_recall`).
        unit: ``"m"`` or ``"frames"``.

    Returns:
        The :class:`ErrorRecallCurve` (T points).
    """
    cost, correct = _check_inputs(cost, correct, n_with_ground_truth)
    error = torch.as_tensor(error).detach().cpu().double()
    if error.shape != cost.shape:
        raise ValueError(
            f"error must have the shape of cost {tuple(cost.shape)}, got {tuple(error.shape)}"
        )
    if unit not in ("m", "frames"):
        raise ValueError(f"unit must be 'm' or 'frames', got {unit!r}")
    order = torch.argsort(cost, stable=True)
    thresholds, n_accepted, n_correct = _sweep(cost, correct)
    ends = (n_accepted - 1).tolist()  # last accepted position (in cost order) at each threshold
    mean_error, median_error = _prefix_mean_median(error[order].tolist(), ends)
    return ErrorRecallCurve(
        thresholds=thresholds,
        recall=n_correct.double() / n_with_ground_truth,
        precision=n_correct.double() / n_accepted.double(),
        mean_error=torch.tensor(mean_error, dtype=torch.float64),
        median_error=torch.tensor(median_error, dtype=torch.float64),
        unit=unit,
    )


def _check_inputs(
    cost: torch.Tensor, correct: torch.Tensor, n_with_ground_truth: int
) -> tuple[torch.Tensor, torch.Tensor]:
    cost = torch.as_tensor(cost).detach().cpu()
    correct = torch.as_tensor(correct).detach().cpu()
    if cost.ndim != 1 or not cost.is_floating_point():
        raise ValueError(
            f"cost must be a (A,) float tensor, got shape {tuple(cost.shape)} dtype {cost.dtype}"
        )
    if correct.dtype != torch.bool or correct.shape != cost.shape:
        raise ValueError(
            f"correct must be a bool tensor of shape {tuple(cost.shape)}, got shape "
            f"{tuple(correct.shape)} dtype {correct.dtype}"
        )
    bad = ~torch.isfinite(cost)
    if bad.any():
        first = torch.nonzero(bad).flatten()[:5].tolist()
        raise ValueError(
            f"cost of answered frames must be finite, got NaN or inf at positions {first}"
        )
    n_correct = int(correct.sum())
    if int(n_with_ground_truth) < max(1, n_correct):
        raise ValueError(
            f"n_with_ground_truth must be >= 1 and >= the {n_correct} correct hypotheses, "
            f"got {n_with_ground_truth}"
        )
    return cost.double(), correct


def _sweep(
    cost: torch.Tensor, correct: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Distinct thresholds (T,), accepted (T,) and correct (T,) counts at each."""
    order = torch.argsort(cost, stable=True)
    sorted_cost = cost[order]
    cum_correct = torch.cumsum(correct[order].long(), dim=0)
    # last position of each tie group: accepting a cost accepts all its ties
    is_last = torch.ones_like(sorted_cost, dtype=torch.bool)
    is_last[:-1] = sorted_cost[1:] != sorted_cost[:-1]
    last = torch.nonzero(is_last).flatten()
    return sorted_cost[last], last + 1, cum_correct[last]


def _prefix_mean_median(values: list[float], ends: list[int]) -> tuple[list[float], list[float]]:
    """Mean and median of the non-NaN values among values[: end + 1] for each end (sorted)."""
    low: list[float] = []  # max-heap (negated) holding the lower half
    high: list[float] = []  # min-heap holding the upper half
    total, count, i = 0.0, 0, 0
    means, medians = [], []
    for end in ends:
        while i <= end:
            v = values[i]
            i += 1
            if math.isnan(v):
                continue
            total += v
            count += 1
            if low and v > -low[0]:
                heapq.heappush(high, v)
            else:
                heapq.heappush(low, -v)
            if len(low) > len(high) + 1:
                heapq.heappush(high, -heapq.heappop(low))
            elif len(high) > len(low):
                heapq.heappush(low, -heapq.heappop(high))
        if count == 0:
            means.append(math.nan)
            medians.append(math.nan)
            continue
        means.append(total / count)
        medians.append(-low[0] if count % 2 else (-low[0] + high[0]) / 2)
    return means, medians
