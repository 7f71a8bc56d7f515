"""The study's figures: one metric of one method against the number of scales, a line per ratio.

The figure itself is :func:`mspr_torch.eval.plots.plot_study`; it is imported when a
figure is drawn, so importing :mod:`mspr_torch.studies` never loads matplotlib.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from mspr_torch.studies.grid import RATIO_ROOT
from mspr_torch.studies.table import StudyRow

#: (metric attribute of StudyRow, axis label) of each figure.
FIGURES = (("r100p", "recall at 100 % precision"), ("auc", "area under the PR curve"))


def plot_study_rows(
    rows: Sequence[StudyRow],
    out_dir: str | Path,
    *,
    title: str,
    baseline_sizes: tuple[float, ...],
    level: float,
    method: str = "multi_scale",
    baseline_method: str = "single_scale",
) -> list[Path]:
    """Write ``study_r100p.png`` and ``study_auc.png`` from the study's rows.

    Args:
        rows: from :func:`~mspr_torch.studies.aggregate.aggregate_study`.
        out_dir: destination folder.
        title: first line of each figure's title (dataset, traverses, features).
        baseline_sizes: sizes of the baseline setting, drawn as a dashed line with its
            interval as a band (left out when that row did not run).
        level: interval coverage, for the title.
        method: the method whose metric is drawn.
        baseline_method: the baseline row's method.

    Returns:
        The two PNG paths.
    """
    from mspr_torch.eval import plots  # the only matplotlib importer

    out_dir = Path(out_dir)
    base = next(
        (r for r in rows if r.ok and r.sizes == baseline_sizes and r.method == baseline_method),
        None,
    )
    paths = []
    for metric, label in FIGURES:
        lines = {}
        for k in sorted({r.ratio_k for r in rows}):
            pts = sorted((r for r in rows if r.method == method and r.ratio_k == k), key=lambda r: r.count)
            lines[f"ratio 2^({k}/{RATIO_ROOT}) = {pts[0].ratio:.3f}"] = (
                [r.count for r in pts],
                [getattr(r, metric) for r in pts],
                [getattr(r, f"{metric}_lo") for r in pts],
                [getattr(r, f"{metric}_hi") for r in pts],
            )
        ref = None
        if base is not None:
            ref = (getattr(base, metric), getattr(base, f"{metric}_lo"), getattr(base, f"{metric}_hi"))
        path = out_dir / f"study_{metric}.png"
        plots.plot_study(
            lines,
            path,
            ylabel=f"{label} ({method})",
            title=f"{title}\nerror bars: {100 * level:g} % bootstrap over query frames",
            baseline=ref,
            baseline_label=f"single scale {baseline_sizes[0]:g} ({baseline_method})",
        )
        paths.append(path)
    return paths
