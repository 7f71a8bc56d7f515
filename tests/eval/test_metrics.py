"""Metrics on hand-computed cases, cross-checked against torchmetrics and numpy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchmetrics.functional.classification import (
    binary_average_precision,
    binary_precision_recall_curve,
)

from mspr_torch.eval import (
    auc,
    average_precision,
    correct_matches,
    error_recall,
    evaluate_match,
    localisation_error,
    pr_curve,
    recall_at_1,
    recall_at_100p,
    recall_at_k,
    sweep_error_recall,
    sweep_precision_recall,
    threshold_at_100p,
)
from mspr_torch.match import Match

INF = math.inf


def _gt(rows: list[list[int]], n_r: int) -> torch.Tensor:
    gt = torch.zeros(len(rows), n_r, dtype=torch.bool)
    for q, refs in enumerate(rows):
        gt[q, refs] = True
    return gt


def _f64(values: list[float]) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def _match(index, cost, ranked=None) -> Match:
    return Match(
        torch.tensor(index, dtype=torch.long),
        torch.tensor(cost, dtype=torch.float64),
        None if ranked is None else torch.tensor(ranked, dtype=torch.long),
    )


# Five query frames, four reference frames:
#   q0 correct (cost .1); q1 wrong (.3); q2 correct (.2) tied with q3 (.2), which has no
#   ground truth (so a false positive); q4 unanswered (a miss). 4 frames have ground truth.
GT5 = _gt([[0], [1], [2], [], [3]], 4)
M5 = _match([0, 2, 2, 1, -1], [0.1, 0.3, 0.2, 0.2, INF])


def test_hand_computed_five_queries_curve() -> None:
    curve = pr_curve(M5, GT5)
    torch.testing.assert_close(curve.thresholds, _f64([-INF, 0.1, 0.2, 0.3]))
    assert curve.n_accepted.tolist() == [0, 1, 3, 4]
    assert curve.n_correct.tolist() == [0, 1, 2, 2]
    torch.testing.assert_close(curve.precision, _f64([1, 1, 2 / 3, 1 / 2]))
    torch.testing.assert_close(curve.recall, _f64([0, 1 / 4, 2 / 4, 2 / 4]))


def test_hand_computed_five_queries_metrics() -> None:
    m = evaluate_match(M5, GT5)
    # the tie at .2 holds a false positive, so 100 % precision stops at .1
    assert m.recall_at_100p == pytest.approx(0.25)
    assert m.threshold_at_100p == pytest.approx(0.1)
    assert m.auc == pytest.approx(0.25 * 1 + 0.25 * (1 + 2 / 3) / 2 + 0.0)
    assert m.ap == pytest.approx(0.25 * 1 + 0.25 * 2 / 3 + 0.0)
    assert m.recall_at_1 == pytest.approx(2 / 4)
    assert m.recall_at_5 is None
    assert (m.n_queries, m.n_with_ground_truth, m.n_answered) == (5, 4, 4)
    assert m.error_unit == "frames"
    assert m.mean_error_at_100p == 0.0 and m.median_error_at_100p == 0.0
    assert correct_matches(M5, GT5).tolist() == [True, False, True, False, False]
    d = m.to_dict()
    required = {"recall_at_100p", "auc", "ap", "recall_at_1", "n_queries", "n_with_ground_truth"}
    assert required <= set(d)


def test_all_correct_with_ties() -> None:
    gt = torch.eye(4, dtype=torch.bool)
    m = evaluate_match(_match([0, 1, 2, 3], [1.0, 1.0, 1.0, 1.0]), gt)
    assert (m.recall_at_100p, m.auc, m.ap, m.recall_at_1) == (1.0, 1.0, 1.0, 1.0)
    assert len(pr_curve(_match([0, 1, 2, 3], [1.0] * 4), gt)) == 2  # start + one tie group


def test_all_wrong() -> None:
    gt = torch.eye(4, dtype=torch.bool)
    match = _match([1, 2, 3, 0], [1.0, 2.0, 3.0, 4.0])
    m = evaluate_match(match, gt)
    assert (m.recall_at_100p, m.auc, m.ap, m.recall_at_1) == (0.0, 0.0, 0.0, 0.0)
    assert m.threshold_at_100p is None and m.mean_error_at_100p is None
    assert pr_curve(match, gt).precision.tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]
    assert threshold_at_100p(pr_curve(match, gt)) == -INF


def test_zero_precision_at_the_most_confident_match() -> None:
    gt = torch.eye(4, dtype=torch.bool)
    m = evaluate_match(_match([1, 1, 2, 3], [0.1, 0.2, 0.3, 0.4]), gt)
    assert m.recall_at_100p == 0.0
    p = [1, 0, 1 / 2, 2 / 3, 3 / 4]
    r = [0, 0, 1 / 4, 2 / 4, 3 / 4]
    expected_auc = sum((r[i] - r[i - 1]) * (p[i] + p[i - 1]) / 2 for i in range(1, 5))
    assert m.auc == pytest.approx(expected_auc) and m.auc == pytest.approx(0.385416666)
    assert m.ap == pytest.approx(0.25 * (1 / 2 + 2 / 3 + 3 / 4))
    assert m.recall_at_1 == pytest.approx(0.75)


def test_nothing_answered() -> None:
    gt = torch.eye(3, dtype=torch.bool)
    m = evaluate_match(_match([-1, -1, -1], [INF, INF, INF]), gt)
    assert (m.recall_at_100p, m.auc, m.ap, m.recall_at_1, m.n_answered) == (0.0, 0.0, 0.0, 0.0, 0)
    assert m.threshold_at_100p is None


def test_unanswered_cost_is_ignored() -> None:
    """An unanswered frame never enters the sweep, whatever cost it carries."""
    gt = torch.eye(3, dtype=torch.bool)
    a = evaluate_match(_match([0, -1, 2], [0.5, 0.0, 0.7]), gt)
    b = evaluate_match(_match([0, -1, 2], [0.5, INF, 0.7]), gt)
    assert a == b and a.recall_at_100p == pytest.approx(2 / 3)


def test_recall_at_5_with_padding() -> None:
    # q2's ground truth contains reference 0: a -1 pad must not count as a hit on it
    gt = _gt([[0], [1], [0, 2], [3]], 6)
    ranked = [[3, 2, 1, 0, -1], [5, 4, 3, 2, 0], [-1] * 5, [3, 0, 1, 2, 4]]
    match = _match([3, 5, -1, 3], [1.0, 2.0, INF, 3.0], ranked)
    m = evaluate_match(match, gt)
    assert m.recall_at_5 == pytest.approx(2 / 4)
    assert m.recall_at_1 == pytest.approx(1 / 4)
    assert recall_at_k(match.ranked, gt, 1) == pytest.approx(1 / 4)
    assert recall_at_k(match.ranked, gt, 4) == pytest.approx(2 / 4)
    short = _match([3, 5, -1, 3], [1.0, 2.0, INF, 3.0], [r[:3] for r in ranked])
    assert evaluate_match(short, gt).recall_at_5 is None
    with pytest.raises(ValueError, match="k must be"):
        recall_at_k(short.ranked, gt, 5)


def test_frame_error_recall_hand_computed() -> None:
    er = error_recall(M5, GT5)  # Q != R: aligned frame = centre of the gt set
    loc = localisation_error(M5, GT5)
    assert loc.unit == "frames"
    err = loc.error.tolist()
    assert err[:3] == [0.0, 1.0, 0.0] and math.isnan(err[3]) and math.isnan(err[4])
    torch.testing.assert_close(er.thresholds, torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64))
    torch.testing.assert_close(er.recall, torch.tensor([0.25, 0.5, 0.5], dtype=torch.float64))
    torch.testing.assert_close(er.mean_error, torch.tensor([0.0, 0.0, 1 / 3], dtype=torch.float64))
    torch.testing.assert_close(er.median_error, torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64))


def test_frame_error_aligned_when_same_length() -> None:
    gt = _gt([[0, 1], [0, 1, 2], [1, 2, 3], [2, 3]], 4)  # tolerance 1, clipped at the ends
    match = _match([1, 3, 2, 0], [0.1, 0.2, 0.3, 0.4])
    assert localisation_error(match, gt).error.tolist() == [1.0, 2.0, 0.0, 3.0]


def test_metre_error_hand_computed() -> None:
    # q's ground truth: itself and the previous reference frame (wrapping)
    gt = torch.eye(4, dtype=torch.bool) | torch.eye(4, dtype=torch.bool).roll(-1, 1)
    q_pos = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]])
    r_pos = q_pos + np.array([0.0, 3.0])  # references 3 m to the side
    # q2 -> r1 (correct, .05, sqrt(109) m); q0 -> r0 (correct, .1, 3 m);
    # q1 -> r2 (wrong, .2, sqrt(109) m); q3 unanswered
    match = _match([0, 2, 1, -1], [0.1, 0.2, 0.05, INF])
    m = evaluate_match(match, gt, query_positions_m=q_pos, reference_positions_m=r_pos)
    assert m.error_unit == "m"
    assert m.recall_at_100p == pytest.approx(0.5) and m.threshold_at_100p == pytest.approx(0.1)
    assert m.mean_error_at_100p == pytest.approx((3.0 + math.sqrt(109.0)) / 2)
    assert m.median_error_at_100p == pytest.approx((3.0 + math.sqrt(109.0)) / 2)
    er = error_recall(match, gt, query_positions_m=q_pos, reference_positions_m=r_pos)
    assert er.unit == "m"
    torch.testing.assert_close(er.recall, torch.tensor([0.25, 0.5, 0.5], dtype=torch.float64))
    assert er.mean_error.tolist() == pytest.approx(
        [math.sqrt(109.0), (3.0 + math.sqrt(109.0)) / 2, (3.0 + 2 * math.sqrt(109.0)) / 3]
    )
    assert er.median_error[-1].item() == pytest.approx(math.sqrt(109.0))


def test_prefix_median_matches_numpy() -> None:
    g = torch.Generator().manual_seed(0)
    n = 200
    gt = torch.eye(n, dtype=torch.bool)
    index = torch.randint(0, n, (n,), generator=g)
    index[::7] = -1
    cost = torch.randint(0, 40, (n,), generator=g).double()  # many ties
    match = Match(index, torch.where(index >= 0, cost, INF))
    er = error_recall(match, gt)
    err = localisation_error(match, gt).error
    for t, mean, med in zip(er.thresholds, er.mean_error, er.median_error):
        sel = err[(index >= 0) & (match.cost <= t)].numpy()
        assert mean.item() == pytest.approx(np.mean(sel))
        assert med.item() == pytest.approx(np.median(sel))


def _random_case(seed: int, n: int = 80, with_unanswered: bool = True):
    g = torch.Generator().manual_seed(seed)
    q = torch.arange(n)
    gt = (q[:, None] - q[None, :]).abs() <= 1
    gt[:6] = False  # frames without ground truth
    index = torch.where(
        torch.rand(n, generator=g) < 0.6, q, torch.randint(0, n, (n,), generator=g)
    )
    if with_unanswered:
        index[torch.rand(n, generator=g) < 0.15] = -1
    cost = torch.round(torch.rand(n, generator=g) * 20) / 20  # ties, in [0, 1]
    return Match(index, torch.where(index >= 0, cost.double(), INF)), gt


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pr_curve_matches_torchmetrics(seed: int) -> None:
    match, gt = _random_case(seed)
    curve = pr_curve(match, gt)
    answered = match.answered
    correct = correct_matches(match, gt)[answered]
    preds = 1.0 - match.cost[answered]  # scores in [0, 1]: torchmetrics applies no sigmoid
    tm_p, tm_r, tm_t = binary_precision_recall_curve(preds, correct.long())
    n_gt = int(gt.any(1).sum())
    n_pos = int(correct.sum())
    torch.testing.assert_close(curve.thresholds[1:], (1.0 - tm_t).flip(0).double())
    torch.testing.assert_close(curve.precision[1:], tm_p[:-1].flip(0).double())
    # torchmetrics divides by the correct answered frames, we by all frames with gt
    torch.testing.assert_close(curve.recall[1:], tm_r[:-1].flip(0).double() * n_pos / n_gt)
    assert n_pos < n_gt  # the case exercises missed frames


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ap_is_torchmetrics_ap_rescaled(seed: int) -> None:
    match, gt = _random_case(seed)
    answered = match.answered
    correct = correct_matches(match, gt)[answered]
    tm_ap = binary_average_precision(1.0 - match.cost[answered], correct.long()).item()
    m = evaluate_match(match, gt)
    # torchmetrics sums in float32
    assert m.ap == pytest.approx(tm_ap * int(correct.sum()) / m.n_with_ground_truth, rel=1e-6)


def test_ap_equals_torchmetrics_when_every_gt_frame_is_answered_correctly() -> None:
    match, gt = _random_case(3, with_unanswered=False)
    has_gt = gt.any(1)
    index = torch.where(has_gt, torch.arange(gt.shape[0]), match.index)  # correct where gt
    match = Match(index, match.cost)
    correct = correct_matches(match, gt)
    assert correct.sum() == has_gt.sum() and (~correct).any()  # false positives remain
    tm_ap = binary_average_precision(1.0 - match.cost, correct.long()).item()
    m = evaluate_match(match, gt)
    assert m.ap == pytest.approx(tm_ap, rel=1e-6)
    assert m.ap != pytest.approx(m.auc)  # the two summaries differ


def test_auc_matches_numpy_trapezoid() -> None:
    match, gt = _random_case(4)
    curve = pr_curve(match, gt)
    trapezoid = getattr(np, "trapezoid", None) or np.trapz
    assert auc(curve) == pytest.approx(trapezoid(curve.precision.numpy(), curve.recall.numpy()))
    assert recall_at_100p(curve) == pytest.approx(evaluate_match(match, gt).recall_at_100p)
    assert average_precision(curve) == pytest.approx(evaluate_match(match, gt).ap)
    assert curve.recall[-1].item() == pytest.approx(recall_at_1(match, gt))  # all accepted


def test_curve_functions_check_their_inputs() -> None:
    cost, correct = torch.tensor([0.1, 0.2]), torch.tensor([True, True])
    assert sweep_precision_recall(cost, correct, 4).recall.tolist() == [0.0, 0.25, 0.5]
    with pytest.raises(ValueError, match="finite"):
        sweep_precision_recall(torch.tensor([0.1, INF]), correct, 4)
    with pytest.raises(ValueError, match="n_with_ground_truth"):
        sweep_precision_recall(cost, correct, 1)
    with pytest.raises(ValueError, match="bool"):
        sweep_precision_recall(cost, torch.tensor([1, 0]), 4)
    with pytest.raises(ValueError, match="unit"):
        sweep_error_recall(cost, correct, torch.zeros(2), 4, "km")
    with pytest.raises(ValueError, match="shape"):
        sweep_error_recall(cost, correct, torch.zeros(3), 4, "m")


def test_recall_at_1_counts_only_frames_with_ground_truth() -> None:
    gt = _gt([[0], [], [2]], 3)
    assert recall_at_1(_match([0, 1, 2], [1.0, 0.0, 2.0]), gt) == pytest.approx(1.0)


def test_device_and_dtype_follow_input() -> None:
    gt = torch.eye(4, dtype=torch.bool)
    a = evaluate_match(Match(torch.tensor([0, 1, 3, 2], dtype=torch.int32),
                             torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float32)), gt)
    b = evaluate_match(_match([0, 1, 3, 2], [0.1, 0.2, 0.3, 0.4]), gt)
    assert a.recall_at_100p == b.recall_at_100p == 0.5 and a.auc == pytest.approx(b.auc)


@pytest.mark.parametrize(
    ("index", "cost", "gt", "message"),
    [
        ([0, 1, 2], [0.1, math.nan, 0.3], torch.eye(3, dtype=torch.bool), "NaN"),
        ([0, -1, 2], [0.1, math.nan, 0.3], torch.eye(3, dtype=torch.bool), "NaN"),
        ([0, 1, 2], [0.1, INF, 0.3], torch.eye(3, dtype=torch.bool), "infinite"),
        ([0, 1, 2], [0.1, -INF, 0.3], torch.eye(3, dtype=torch.bool), "infinite"),
        ([0, 3, 2], [0.1, 0.2, 0.3], torch.eye(3, dtype=torch.bool), "0..2"),
        ([0, -2, 2], [0.1, 0.2, 0.3], torch.eye(3, dtype=torch.bool), "-1"),
        ([0, 1, 2], [0.1, 0.2, 0.3], torch.eye(4, dtype=torch.bool), "Q=4"),
        ([0, 1, 2], [0.1, 0.2, 0.3], torch.eye(3), "bool"),
        ([0, 1, 2], [0.1, 0.2, 0.3], torch.zeros(3, 3, dtype=torch.bool), "undefined"),
    ],
)
def test_check_inputs_rejects(index, cost, gt, message) -> None:
    with pytest.raises(ValueError, match=message):
        evaluate_match(_match(index, cost), gt)


def test_check_inputs_rejects_bad_positions_and_ranked() -> None:
    gt = torch.eye(3, dtype=torch.bool)
    match = _match([0, 1, 2], [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="both"):
        evaluate_match(match, gt, query_positions_m=np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        evaluate_match(match, gt, query_positions_m=np.zeros((3, 3)),
                       reference_positions_m=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        evaluate_match(match, gt, query_positions_m=np.full((3, 2), np.nan),
                       reference_positions_m=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="ranked"):
        evaluate_match(_match([0, 1, 2], [0.1, 0.2, 0.3], [[0], [5], [1]]), gt)
    with pytest.raises(ValueError, match="integer"):
        evaluate_match(Match(torch.tensor([0.0, 1.0, 2.0]), torch.tensor([0.1, 0.2, 0.3])), gt)
