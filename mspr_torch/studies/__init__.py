"""Parameter studies: bootstrap intervals over query frames and paired tests between settings.

Chen, Jacobson, Milford et al. (2016, §5.2) vary the number of scales (1 to 6) and the
ratio between successive scales (2^(1/4) to 2^(5/4)) and compare each setting with a
single scale. A setting is one run of the pipeline (``mspr_torch.pipeline.train``); this
package turns the per-query rows of the runs (``matches.csv``) into point estimates,
percentile bootstrap intervals and paired tests. It is pure numpy/torch (no Hydra; no
matplotlib until a figure is drawn). The driver is ``experiments/param_study.py`` and
the reading guide ``docs/parameter_studies.md``.

One module per step: :mod:`~mspr_torch.studies.grid` (the settings),
:mod:`~mspr_torch.studies.outcomes` (per-query outcomes of a run, point metrics),
:mod:`~mspr_torch.studies.statistics` (bootstrap intervals, paired and McNemar tests),
:mod:`~mspr_torch.studies.aggregate` (the rows: every setting against the baseline),
:mod:`~mspr_torch.studies.table` (``study.csv``, ``study.md``) and
:mod:`~mspr_torch.studies.plots` (the figures).
"""

from mspr_torch.studies.aggregate import StudyResults, aggregate_study
from mspr_torch.studies.grid import (
    RATIO_ROOT,
    StudySetting,
    infeasible_reason,
    ratio_from_exponent,
    study_settings,
)
from mspr_torch.studies.outcomes import (
    PointMetrics,
    QueryOutcomes,
    outcomes_from_match,
    point_metrics,
    read_matches_csv,
)
from mspr_torch.studies.plots import plot_study_rows
from mspr_torch.studies.statistics import (
    Interval,
    McNemarTest,
    MetricSamples,
    PairedTest,
    bootstrap_indices,
    mcnemar_test,
    paired_bootstrap_test,
    percentile_interval,
    resample_metrics,
)
from mspr_torch.studies.table import STUDY_COLUMNS, StudyRow, format_study_markdown, write_study_csv

__all__ = [
    "RATIO_ROOT",
    "STUDY_COLUMNS",
    "Interval",
    "McNemarTest",
    "MetricSamples",
    "PairedTest",
    "PointMetrics",
    "QueryOutcomes",
    "StudyResults",
    "StudyRow",
    "StudySetting",
    "aggregate_study",
    "bootstrap_indices",
    "format_study_markdown",
    "infeasible_reason",
    "mcnemar_test",
    "outcomes_from_match",
    "paired_bootstrap_test",
    "percentile_interval",
    "plot_study_rows",
    "point_metrics",
    "ratio_from_exponent",
    "read_matches_csv",
    "resample_metrics",
    "study_settings",
    "write_study_csv",
]
