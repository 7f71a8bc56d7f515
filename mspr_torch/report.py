"""Export of one run: metrics.json, curves, matches, plots and the console table.

Every file is written atomically, so a killed run never leaves a half-written one.
What is written comes from :class:`ExportSettings` (``conf/eval``).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mspr_torch.data.route import RoutePair
from mspr_torch.files import atomic_open
from mspr_torch.eval.export import (
    format_table,
    write_matches_csv,
    write_metrics_json,
    write_pr_curves_csv,
)
from mspr_torch.eval.metrics import threshold_at_100p
from mspr_torch.eval.speed import ground_truth_speed
from mspr_torch.eval.suite import RunEvaluation

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExportSettings:
    """Which files a run writes, and how its figures look (``conf/eval/default.yaml``).

    Attributes:
        metrics_json: file name of the metrics (keys: ``docs/metrics.md``).
        pr_curves_csv: file name of the PR curves (method, threshold, precision, recall).
        matches_csv: file name of every method's matches, or None to skip.
        plots: write the PNG figures.
        plot_dir: folder of the figures, inside the run folder.
        n_multi_scale_queries: query frames shown in the per-scale hypothesis figure.
        max_matrix_pixels: cost / ground-truth images are pooled to at most this.
        error_recall_statistic: "median", "mean" or "both".
        dpi: resolution of the figures.
    """

    metrics_json: str = "metrics.json"
    pr_curves_csv: str = "pr_curves.csv"
    matches_csv: str | None = "matches.csv"
    plots: bool = True
    plot_dir: str = "plots"
    n_multi_scale_queries: int = 6
    max_matrix_pixels: int = 1_000_000
    error_recall_statistic: str = "both"
    dpi: int = 120


def export_run(
    ev: ExportSettings,
    out: Path,
    pair: RoutePair,
    scored: RunEvaluation,
    run_info: Mapping[str, Any] | None = None,
) -> None:
    """Write every output of a run into ``out`` and print the methods table.

    Args:
        ev: what to write. out: the run folder. pair: the evaluated pair.
        scored: every method's scored result.
        run_info: the ``run`` block of ``metrics.json`` (features, scales, seed, ...).
    """
    rows = scored.table_rows()
    ordered = scored.ordered()
    write_metrics_json(
        out / ev.metrics_json,
        pair.describe(),
        rows,
        extra={"run": {**dict(run_info or {}), "verification": verification_rule(scored)}},
    )
    write_pr_curves_csv(out / ev.pr_curves_csv, {k: scored.methods[k].curve for k in ordered})
    if ev.matches_csv:
        write_matches_csv(
            out / ev.matches_csv, {k: scored.methods[k].result.match for k in ordered}, pair.ground_truth
        )
    # oracle choices saw the query's ground truth: say so wherever they are shown
    headline = {display_name(scored, k): rows[k] for k in scored.headline()}
    table = format_table(headline)
    with atomic_open(out / "table.md") as f:
        f.write(format_table(headline, markdown=True) + "\n")
    if ev.plots:
        _plots(ev, out / ev.plot_dir, pair, scored)
    print(f"\n{pair.name}: {pair.reference.name} -> {pair.query.name} "
          f"({len(pair.reference)} reference, {len(pair.query)} query frames, tolerance {pair.tolerance})")
    print(table)
    print(f"outputs: {out}")


def display_name(scored: RunEvaluation, name: str) -> str:
    """The name shown in tables and plots: oracle choices are labelled as such."""
    return f"{name} (oracle)" if scored.methods[name].oracle_of is not None else name


#: Results drawn as match plots against the ground truth, when present.
MATCH_PLOTS = ("multi_scale", "single_scale", "seqslam")


def _plots(ev: ExportSettings, plot_dir: Path, pair: RoutePair, scored: RunEvaluation) -> None:
    from mspr_torch.eval import plots  # the only matplotlib importer, loaded only when plotting

    plot_dir.mkdir(parents=True, exist_ok=True)
    title = f"{pair.name}: {pair.reference.name} -> {pair.query.name}"
    headline = scored.headline()
    shown = {display_name(scored, k): scored.methods[k].curve for k in headline}
    plots.plot_pr_curves(shown, plot_dir / "pr_curves.png", f"Precision-recall, {title}", dpi=ev.dpi)
    for name in MATCH_PLOTS:
        if name in scored.methods:
            m = scored.methods[name]
            plots.plot_ground_truth(
                m.result.match, pair.ground_truth, plot_dir / f"matches_{name}.png",
                f"{name} matches, {title}", threshold=threshold_at_100p(m.curve),
                max_pixels=ev.max_matrix_pixels, dpi=ev.dpi,
            )
    drawn = next((k for k in headline if scored.methods[k].result.plots is not None), None)
    if drawn is not None:
        data = scored.methods[drawn].result.plots
        if data.cost_matrix is not None:
            plots.plot_cost_matrix(
                data.cost_matrix, plot_dir / "cost_matrix.png",
                matches=dict(data.cost_matrix_matches),
                title=f"Sequence cost, smallest scale ({data.space}), {title}",
                max_pixels=ev.max_matrix_pixels, dpi=ev.dpi,
            )
        final = scored.methods[drawn].result.match.index
        answered = torch.nonzero(final >= 0).squeeze(1)
        n = int(ev.n_multi_scale_queries)
        if data.per_scale_index and answered.numel():
            pick = answered[torch.linspace(0, answered.numel() - 1, min(n, answered.numel())).long()]
            coarse_first = dict(reversed(list(data.per_scale_index.items())))
            plots.plot_multi_scale(
                coarse_first, final, pair.ground_truth, pick.tolist(),
                plot_dir / "multi_scale.png", f"Hypotheses per scale, {title}", dpi=ev.dpi,
            )
    speeds = {k: scored.methods[k].result.match.speed for k in MATCH_PLOTS
              if k in scored.methods and scored.methods[k].result.match.speed is not None}
    if speeds:
        plots.plot_speed(speeds, plot_dir / "speed.png", f"Matched speed, {title}",
                         true_speed=ground_truth_speed(pair.ground_truth), dpi=ev.dpi)
    err = {k: scored.methods[k].error_curve for k in headline}
    plots.plot_error_recall(err, plot_dir / "error_recall.png", f"Localisation error, {title}",
                            statistic=ev.error_recall_statistic, dpi=ev.dpi)


def verification_rule(scored: RunEvaluation) -> str | None:
    """The combination rule of the first multi-scale result (its ``mode``), if any."""
    return next((m.result.extra["mode"] for m in scored.methods.values() if "mode" in m.result.extra), None)
