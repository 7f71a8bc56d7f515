"""Score every result of a run against the ground truth, the same way for all methods."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mspr_torch.data.route import RoutePair
from mspr_torch.eval.curves import ErrorRecallCurve, PRCurve
from mspr_torch.eval.metrics import MethodMetrics, error_recall, evaluate_match, pr_curve
from mspr_torch.methods.results import MethodResult
from mspr_torch.methods.suite import MethodRun


@dataclass(frozen=True)
class EvaluatedResult:
    """One result with its scores.

    Attributes:
        result: the method's result (match, extra keys, plot data).
        metrics: its MethodMetrics. curve: its PR curve. error_curve: its error-recall curve.
        oracle_of: for an oracle choice, the name of the chosen result; else None.
    """

    result: MethodResult
    metrics: MethodMetrics
    curve: PRCurve
    error_curve: ErrorRecallCurve
    oracle_of: str | None = None

    def row(self) -> dict[str, Any]:
        """The result's ``metrics.json`` entry: its metrics plus its extra keys."""
        return {**self.metrics.to_dict(), **dict(self.result.extra)}


@dataclass(frozen=True)
class RunEvaluation:
    """Every result of a run, scored, in the run's order (oracle choices after their candidates).

    Attributes:
        methods: per name its EvaluatedResult.
        index_space: "frames" or "distance steps" (of sequence matching).
    """

    methods: dict[str, EvaluatedResult] = field(default_factory=dict)
    index_space: str = "frames"

    def headline(self) -> list[str]:
        """Names shown in the console table and plots, in order."""
        return [k for k, v in self.methods.items() if v.result.headline]

    def ordered(self) -> list[str]:
        """Headline names first, then the rest (``metrics.json`` order)."""
        head = self.headline()
        return head + [k for k in self.methods if k not in head]

    def table_rows(self) -> dict[str, dict[str, Any]]:
        """The ``metrics.json`` ``methods`` block."""
        return {k: self.methods[k].row() for k in self.ordered()}


def evaluate_run(run: MethodRun, pair: RoutePair) -> RunEvaluation:
    """Score every result of ``run`` on ``pair``'s ground truth; resolve oracle choices.

    An oracle choice is the candidate with the highest AUC (the first on ties), copied
    under the choice's name.
    """
    pos = _positions(pair)
    out = RunEvaluation(index_space=run.index_space)
    pending = list(run.oracle_choices)
    for name, result in run.results.items():
        out.methods[name] = EvaluatedResult(
            result,
            evaluate_match(result.match, pair.ground_truth, **pos),
            pr_curve(result.match, pair.ground_truth),
            error_recall(result.match, pair.ground_truth, **pos),
        )
        for choice in [c for c in pending if c.candidates[-1] == name]:
            out.methods[choice.name] = _choose(choice.name, choice.candidates, out)
            pending.remove(choice)
    for choice in pending:
        out.methods[choice.name] = _choose(choice.name, choice.candidates, out)
    return out


def _choose(name: str, candidates: tuple[str, ...], scored: RunEvaluation) -> EvaluatedResult:
    best, best_auc = None, -1.0
    for k in candidates:
        if scored.methods[k].metrics.auc > best_auc:
            best, best_auc = k, scored.methods[k].metrics.auc
    chosen = scored.methods[best]
    result = MethodResult(name, chosen.result.match, dict(chosen.result.extra), headline=True)
    return EvaluatedResult(result, chosen.metrics, chosen.curve, chosen.error_curve, oracle_of=best)


def _positions(pair: RoutePair) -> dict:
    if pair.query.positions_m is not None and pair.reference.positions_m is not None:
        return {"query_positions_m": pair.query.positions_m, "reference_positions_m": pair.reference.positions_m}
    return {}
