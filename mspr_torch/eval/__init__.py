"""Evaluation: metrics (pure functions), threshold curves and atomic export.

Plots live in :mod:`mspr_torch.eval.plots` (the only matplotlib importer) and are
imported from there explicitly, so importing this package never loads matplotlib.
Definitions of every metric: ``docs/metrics.md``.
"""

from mspr_torch.eval.curves import (
    ErrorRecallCurve,
    PRCurve,
    sweep_error_recall,
    sweep_precision_recall,
)
from mspr_torch.eval.export import (
    format_table,
    write_matches_csv,
    write_metrics_json,
    write_pr_curves_csv,
)
from mspr_torch.eval.metrics import (
    LocalisationError,
    MethodMetrics,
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
    threshold_at_100p,
)

__all__ = [
    "ErrorRecallCurve",
    "LocalisationError",
    "MethodMetrics",
    "PRCurve",
    "auc",
    "average_precision",
    "correct_matches",
    "error_recall",
    "evaluate_match",
    "format_table",
    "localisation_error",
    "pr_curve",
    "recall_at_1",
    "recall_at_100p",
    "recall_at_k",
    "sweep_error_recall",
    "sweep_precision_recall",
    "threshold_at_100p",
    "write_matches_csv",
    "write_metrics_json",
    "write_pr_curves_csv",
]
