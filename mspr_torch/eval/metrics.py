"""Place recognition metrics of one :class:`~mspr_torch.match.Match` against a ground-truth mask.

Pure functions, following the evaluation of Chen, Jacobson, Milford et al.
(2014-2016): every query frame gets at most one hypothesis; a threshold on its cost
decides whether it is accepted; the headline number is the recall reached at 100 %
precision. Area under the PR curve, average precision, recall@1/@5 and the
localisation error of accepted matches complete the picture. The exact definitions,
including how unanswered frames and frames without ground truth count, are in
``docs/metrics.md``; the keys of :meth:`MethodMetrics.to_dict` are the keys of
``metrics.json``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from mspr_torch.eval.curves import (
    ErrorRecallCurve,
    PRCurve,
    sweep_error_recall,
    sweep_precision_recall,
)
from mspr_torch.match import Match

RECALL_AT_K = 5  # the K of ``recall_at_5``


@dataclass(frozen=True)
class LocalisationError:
    """Localisation error of every query frame's hypothesis.

    Attributes:
        error: (Q,) float64; NaN for unanswered frames and where the error is undefined.
        unit: ``"m"`` (both routes have positions) or ``"frames"``.
    """

    error: torch.Tensor
    unit: str


@dataclass(frozen=True)
class MethodMetrics:
    """Scalar metrics of one method on one route pair (one ``methods`` entry of metrics.json).

    Attributes:
        recall_at_100p: largest recall at which precision is exactly 1 (0 if none).
        auc: trapezoidal area under the PR curve, from the (recall 0, precision 1) start.
        ap: average precision, sum over curve points of (R_n - R_{n-1}) * P_n.
        recall_at_1: fraction of frames with ground truth whose hypothesis is correct.
        recall_at_5: fraction of frames with ground truth with a correct reference among
            the 5 best ranked candidates; None when the method gives fewer than 5.
        n_queries: Q, all query frames.
        n_with_ground_truth: query frames with a non-empty ground-truth set.
        n_answered: query frames with a hypothesis.
        threshold_at_100p: the cost threshold of the 100 %-precision operating point;
            None when no hypothesis is accepted there.
        mean_error_at_100p: mean localisation error of the matches accepted at that
            operating point; None when there are none (or none has a defined error).
        median_error_at_100p: median of the same errors, or None.
        error_unit: ``"m"`` or ``"frames"``.
    """

    recall_at_100p: float
    auc: float
    ap: float
    recall_at_1: float
    recall_at_5: float | None
    n_queries: int
    n_with_ground_truth: int
    n_answered: int
    threshold_at_100p: float | None
    mean_error_at_100p: float | None
    median_error_at_100p: float | None
    error_unit: str

    def to_dict(self) -> dict:
        """Plain Python values (float, int, str, None) for JSON."""
        return asdict(self)


def correct_matches(match: Match, ground_truth: torch.Tensor) -> torch.Tensor:
    """Which hypotheses are correct.

    Args:
        match: Q hypotheses.
        ground_truth: (Q, R) bool, True where reference r is correct for query q.

    Returns:
        (Q,) bool: answered and ``ground_truth[q, index[q]]``.
    """
    match, gt = _check_inputs(match, ground_truth)
    return _correct(match, gt)


def pr_curve(match: Match, ground_truth: torch.Tensor) -> PRCurve:
    """Precision-recall curve of a threshold sweep over the costs of the answered frames.

    Args:
        match: Q hypotheses (index -1 = unanswered, counted as missed).
        ground_truth: (Q, R) bool.

    Returns:
        The :class:`~mspr_torch.eval.curves.PRCurve`; recall is over the frames with
        ground truth, answered or not.
    """
    match, gt = _check_inputs(match, ground_truth)
    return _pr_curve(match, gt, _correct(match, gt))


def recall_at_100p(curve: PRCurve) -> float:
    """Largest recall at which precision is exactly 1 (0 when the first accepted cost is wrong)."""
    full = curve.n_correct == curve.n_accepted  # exact: counts, not floats
    return float(curve.recall[full].max())


def threshold_at_100p(curve: PRCurve) -> float:
    """Cost threshold of the 100 %-precision operating point (-inf when nothing is accepted)."""
    full = torch.nonzero(curve.n_correct == curve.n_accepted).flatten()
    return float(curve.thresholds[full[-1]])


def auc(curve: PRCurve) -> float:
    """Trapezoidal area under precision (y) against recall (x), including the start point."""
    return float(torch.trapezoid(curve.precision, curve.recall))


def average_precision(curve: PRCurve) -> float:
    """Average precision: sum over points of (R_n - R_{n-1}) * P_n (no interpolation).

    Equals ``torchmetrics`` binary average precision on the answered frames (scores
    -cost, targets = correct) times n_correct_answered / n_with_ground_truth, since
    torchmetrics' recall denominator is the number of correct answered frames.
    """
    return float(torch.sum((curve.recall[1:] - curve.recall[:-1]) * curve.precision[1:]))


def recall_at_1(match: Match, ground_truth: torch.Tensor) -> float:
    """Fraction of query frames with ground truth whose hypothesis is correct (no threshold).

    Args:
        match: Q hypotheses.
        ground_truth: (Q, R) bool.
    """
    match, gt = _check_inputs(match, ground_truth)
    return float(_correct(match, gt).sum()) / _n_with_ground_truth(gt)


def recall_at_k(ranked: torch.Tensor, ground_truth: torch.Tensor, k: int) -> float:
    """Fraction of query frames with ground truth with a correct reference in the k best ranked.

    Args:
        ranked: (Q, K) long, reference frames best first, -1 padded; K >= k.
        ground_truth: (Q, R) bool.
        k: number of candidates considered, 1 <= k <= K.
    """
    q = ranked.shape[0] if isinstance(ranked, torch.Tensor) and ranked.ndim == 2 else 0
    match, gt = _check_inputs(
        Match(torch.full((q,), -1, dtype=torch.long), torch.full((q,), math.inf), ranked),
        ground_truth,
    )
    if not 1 <= k <= match.ranked.shape[1]:
        raise ValueError(f"k must be in 1..K={match.ranked.shape[1]}, got {k}")
    return _recall_at_k(match.ranked, gt, k)


def localisation_error(
    match: Match,
    ground_truth: torch.Tensor,
    *,
    query_positions_m: np.ndarray | torch.Tensor | None = None,
    reference_positions_m: np.ndarray | torch.Tensor | None = None,
) -> LocalisationError:
    """Localisation error of each hypothesis, in metres or frames.

    With both position arrays: the distance in metres between the query position and
    the matched reference position. Otherwise in frames, ``|a_q - index[q]|`` where the
    aligned reference frame ``a_q`` is q itself when Q == R (frame-aligned traverses)
    and otherwise the centre of q's ground-truth set, ``(min + max) / 2`` (undefined,
    NaN, for frames without ground truth).

    Args:
        match: Q hypotheses.
        ground_truth: (Q, R) bool.
        query_positions_m: (Q, 2) metres, or None.
        reference_positions_m: (R, 2) metres, or None.

    Returns:
        :class:`LocalisationError` with (Q,) errors, NaN for unanswered frames.
    """
    match, gt = _check_inputs(match, ground_truth, query_positions_m, reference_positions_m)
    return _localisation_error(match, gt, query_positions_m, reference_positions_m)


def error_recall(
    match: Match,
    ground_truth: torch.Tensor,
    *,
    query_positions_m: np.ndarray | torch.Tensor | None = None,
    reference_positions_m: np.ndarray | torch.Tensor | None = None,
) -> ErrorRecallCurve:
    """Mean and median localisation error of the accepted matches against recall.

    Args:
        match: Q hypotheses.
        ground_truth: (Q, R) bool.
        query_positions_m: (Q, 2) metres, or None (errors in frames).
        reference_positions_m: (R, 2) metres, or None.

    Returns:
        The :class:`~mspr_torch.eval.curves.ErrorRecallCurve`, one point per distinct cost.
    """
    match, gt = _check_inputs(match, ground_truth, query_positions_m, reference_positions_m)
    loc = _localisation_error(match, gt, query_positions_m, reference_positions_m)
    answered = match.answered
    return sweep_error_recall(
        match.cost[answered],
        _correct(match, gt)[answered],
        loc.error[answered],
        _n_with_ground_truth(gt),
        loc.unit,
    )


def evaluate_match(
    match: Match,
    ground_truth: torch.Tensor,
    *,
    query_positions_m: np.ndarray | torch.Tensor | None = None,
    reference_positions_m: np.ndarray | torch.Tensor | None = None,
) -> MethodMetrics:
    """All scalar metrics of one method (curves: :func:`pr_curve`, :func:`error_recall`).

    Args:
        match: Q hypotheses; ``match.ranked`` (Q, K >= 5) enables recall@5.
        ground_truth: (Q, R) bool, at least one query frame with a correct reference.
        query_positions_m: (Q, 2) metres, or None.
        reference_positions_m: (R, 2) metres, or None; errors are in metres only when
            both are given, else in frames.

    Returns:
        The :class:`MethodMetrics`.
    """
    match, gt = _check_inputs(match, ground_truth, query_positions_m, reference_positions_m)
    correct = _correct(match, gt)
    answered = match.answered
    n_gt = _n_with_ground_truth(gt)
    curve = _pr_curve(match, gt, correct)
    loc = _localisation_error(match, gt, query_positions_m, reference_positions_m)

    tau = threshold_at_100p(curve)
    accepted_err = loc.error[answered & (match.cost <= tau)]
    accepted_err = accepted_err[~torch.isnan(accepted_err)]
    has_err = accepted_err.numel() > 0
    has_k = match.ranked is not None and match.ranked.shape[1] >= RECALL_AT_K
    return MethodMetrics(
        recall_at_100p=recall_at_100p(curve),
        auc=auc(curve),
        ap=average_precision(curve),
        recall_at_1=float(correct.sum()) / n_gt,
        recall_at_5=_recall_at_k(match.ranked, gt, RECALL_AT_K) if has_k else None,
        n_queries=int(gt.shape[0]),
        n_with_ground_truth=n_gt,
        n_answered=int(answered.sum()),
        threshold_at_100p=tau if math.isfinite(tau) else None,
        mean_error_at_100p=float(accepted_err.mean()) if has_err else None,
        median_error_at_100p=float(accepted_err.quantile(0.5)) if has_err else None,
        error_unit=loc.unit,
    )


def _check_inputs(
    match: Match,
    ground_truth: torch.Tensor,
    query_positions_m: np.ndarray | torch.Tensor | None = None,
    reference_positions_m: np.ndarray | torch.Tensor | None = None,
) -> tuple[Match, torch.Tensor]:
    """Validate once at the public boundary; returns CPU copies (cost as float64)."""
    if not isinstance(match, Match):
        raise ValueError(f"match must be a Match, got {type(match).__name__}")
    gt = ground_truth
    if not isinstance(gt, torch.Tensor) or gt.dtype != torch.bool or gt.ndim != 2:
        got = f"{type(gt).__name__} {getattr(gt, 'dtype', '')} {tuple(getattr(gt, 'shape', ()))}"
        raise ValueError(f"ground_truth must be a (Q, R) bool tensor, got {got}")
    gt = gt.detach().cpu()
    n_q, n_r = gt.shape
    index, cost = match.index.detach().cpu(), match.cost.detach().cpu()
    if index.shape[0] != n_q:
        raise ValueError(
            f"match has {index.shape[0]} query frames but ground_truth has Q={n_q} rows"
        )
    if index.is_floating_point() or index.dtype == torch.bool or index.is_complex():
        raise ValueError(f"match.index must be an integer tensor, got {index.dtype}")
    if not cost.is_floating_point():
        raise ValueError(f"match.cost must be a float tensor, got {cost.dtype}")
    _check_indices(index, n_r, "match.index")
    nan = torch.isnan(cost)
    if nan.any():
        raise ValueError(
            f"match.cost contains NaN at query frames {_first(nan)}; a cost must be a number "
            f"(+inf only for unanswered frames, index -1)"
        )
    bad = (index >= 0) & ~torch.isfinite(cost)
    if bad.any():
        raise ValueError(
            f"match.cost is infinite at answered query frames {_first(bad)}; +inf is allowed "
            f"only where index is -1 (no answer)"
        )
    ranked = match.ranked
    if ranked is not None:
        ranked = ranked.detach().cpu()
        if ranked.is_floating_point() or ranked.dtype == torch.bool:
            raise ValueError(f"match.ranked must be an integer tensor, got {ranked.dtype}")
        _check_indices(ranked, n_r, "match.ranked")
        ranked = ranked.long()
    if (query_positions_m is None) != (reference_positions_m is None):
        raise ValueError(
            "give both query_positions_m and reference_positions_m (errors in metres) or "
            "neither (errors in frames)"
        )
    if query_positions_m is not None:
        for name, pos, n in (
            ("query_positions_m", query_positions_m, n_q),
            ("reference_positions_m", reference_positions_m, n_r),
        ):
            shape = tuple(np.shape(pos))
            if shape != (n, 2):
                raise ValueError(f"{name} must be ({n}, 2) metres, got {shape}")
            if not np.isfinite(np.asarray(pos, dtype=np.float64)).all():
                raise ValueError(f"{name} contains NaN or inf")
    if not gt.any():
        raise ValueError(
            "ground_truth has no query frame with a correct reference frame; recall is undefined"
        )
    # the cost of unanswered frames is ignored; +inf keeps it out of every threshold
    cost = torch.where(index >= 0, cost.double(), math.inf)
    return Match(index.long(), cost, ranked), gt


def _check_indices(index: torch.Tensor, n_r: int, name: str) -> None:
    bad = (index < -1) | (index >= n_r)
    if bad.any():
        rows = torch.nonzero(bad)[:, 0].unique()[:5].tolist()
        raise ValueError(
            f"{name} must be -1 (no answer) or a reference frame in 0..{n_r - 1}, "
            f"got out-of-range values at query frames {rows}"
        )


def _first(mask: torch.Tensor) -> list[int]:
    return torch.nonzero(mask).flatten()[:5].tolist()


def _correct(match: Match, gt: torch.Tensor) -> torch.Tensor:
    """(Q,) bool: answered and in the ground-truth set (inputs already checked)."""
    q = torch.arange(gt.shape[0])
    return match.answered & gt[q, match.index.clamp(min=0)]


def _n_with_ground_truth(gt: torch.Tensor) -> int:
    """Query frames with a non-empty ground-truth set: the recall denominator."""
    return int(gt.any(dim=1).sum())


def _pr_curve(match: Match, gt: torch.Tensor, correct: torch.Tensor) -> PRCurve:
    """The sweep over the answered frames (inputs checked; ``correct`` from :func:`_correct`)."""
    answered = match.answered
    return sweep_precision_recall(match.cost[answered], correct[answered], _n_with_ground_truth(gt))


def _recall_at_k(ranked: torch.Tensor, gt: torch.Tensor, k: int) -> float:
    top = ranked[:, :k]  # (Q, k)
    hit = gt.gather(1, top.clamp(min=0)) & (top >= 0)  # (Q, k)
    return float(hit.any(dim=1).sum()) / _n_with_ground_truth(gt)


def _localisation_error(
    match: Match,
    gt: torch.Tensor,
    query_positions_m: np.ndarray | torch.Tensor | None,
    reference_positions_m: np.ndarray | torch.Tensor | None,
) -> LocalisationError:
    index = match.index.clamp(min=0)
    if query_positions_m is not None:
        qpos = torch.as_tensor(np.asarray(query_positions_m, dtype=np.float64))
        rpos = torch.as_tensor(np.asarray(reference_positions_m, dtype=np.float64))
        error, unit = torch.linalg.vector_norm(qpos - rpos[index], dim=1), "m"
    else:
        n_q, n_r = gt.shape
        if n_q == n_r:
            aligned = torch.arange(n_q, dtype=torch.float64)
        else:
            cols = torch.arange(n_r, dtype=torch.float64).expand(n_q, n_r)  # (Q, R)
            first = torch.where(gt, cols, math.inf).amin(dim=1)
            last = torch.where(gt, cols, -math.inf).amax(dim=1)
            aligned = torch.where(gt.any(dim=1), (first + last) / 2, math.nan)
        error, unit = (aligned - index.double()).abs(), "frames"
    return LocalisationError(torch.where(match.answered, error, math.nan), unit)
