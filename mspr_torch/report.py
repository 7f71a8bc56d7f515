"""Export of one run: metrics.json, curves, matches, plots and the console table.

Every file is written atomically, so a killed run never leaves a half-written one.
"""

from __future__ import annotations

import logging
import platform
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from mspr_torch.data.route import RoutePair
from mspr_torch.files import atomic_open
from mspr_torch.eval.export import (
    format_table,
    write_matches_csv,
    write_metrics_json,
    write_pr_curves_csv,
)
from mspr_torch.eval.metrics import threshold_at_100p
from mspr_torch.methods import MethodSuite

log = logging.getLogger(__name__)

#: Methods in the console table and the PR plot, in this order (others go to metrics.json).
HEADLINE = (
    "multi_scale", "multi_scale_paper", "multi_scale_euclidean", "single_scale",
    "single_scale_best", "nearest_neighbour", "nearest_neighbour_learned", "seqslam",
)


def export_run(cfg: DictConfig, out: Path, pair: RoutePair, suite: MethodSuite) -> None:
    """Write every output of a run into ``out`` and print the methods table."""
    ev = cfg.eval
    rows = suite.table_rows()
    ordered = {k: rows[k] for k in HEADLINE if k in rows}
    ordered.update({k: v for k, v in rows.items() if k not in ordered})
    write_metrics_json(
        out / ev.metrics_json,
        pair.describe(),
        ordered,
        extra={"run": _run_info(cfg)},
    )
    write_pr_curves_csv(out / ev.pr_curves_csv, {k: suite.curves[k] for k in ordered})
    if ev.get("matches_csv"):
        write_matches_csv(out / ev.matches_csv, {k: suite.matches[k] for k in ordered}, pair.ground_truth)
    headline = {k: rows[k] for k in HEADLINE if k in rows}
    table = format_table(headline)
    with atomic_open(out / "table.md") as f:
        f.write(format_table(headline, markdown=True) + "\n")
    if ev.plots:
        _plots(cfg, out / ev.plot_dir, pair, suite)
    print(f"\n{pair.name}: {pair.reference.name} -> {pair.query.name} "
          f"({len(pair.reference)} reference, {len(pair.query)} query frames, tolerance {pair.tolerance})")
    print(table)
    print(f"outputs: {out}")


def _plots(cfg: DictConfig, plot_dir: Path, pair: RoutePair, suite: MethodSuite) -> None:
    from mspr_torch.eval import plots  # the only matplotlib importer, loaded only when plotting

    ev = cfg.eval
    plot_dir.mkdir(parents=True, exist_ok=True)
    title = f"{pair.name}: {pair.reference.name} -> {pair.query.name}"
    shown = {k: suite.curves[k] for k in HEADLINE if k in suite.curves}
    plots.plot_pr_curves(shown, plot_dir / "pr_curves.png", f"Precision-recall, {title}", dpi=ev.dpi)
    for name in ("multi_scale", "single_scale", "seqslam"):
        if name in suite.matches:
            plots.plot_ground_truth(
                suite.matches[name], pair.ground_truth, plot_dir / f"matches_{name}.png",
                f"{name} matches, {title}", threshold=threshold_at_100p(suite.curves[name]),
                max_pixels=ev.max_matrix_pixels, dpi=ev.dpi,
            )
    if suite.fine_cost is not None and suite.multi_scale is not None:
        space = "distance steps" if suite.resampled is not None else "frames"
        fine = suite.multi_scale.per_scale[0]
        ms = suite.multi_scale.match
        plots.plot_cost_matrix(
            suite.fine_cost, plot_dir / "cost_matrix.png",
            matches={"multi_scale": ms.index, f"single scale s{fine.size}": fine.match.index},
            title=f"Sequence cost, smallest scale ({space}), {title}",
            max_pixels=ev.max_matrix_pixels, dpi=ev.dpi,
        )
    if suite.per_scale_index and "multi_scale" in suite.matches:
        final = suite.matches["multi_scale"].index
        answered = torch.nonzero(final >= 0).squeeze(1)
        n = int(ev.n_multi_scale_queries)
        if answered.numel():
            pick = answered[torch.linspace(0, answered.numel() - 1, min(n, answered.numel())).long()]
            coarse_first = dict(reversed(list(suite.per_scale_index.items())))
            plots.plot_multi_scale(
                coarse_first, final, pair.ground_truth, pick.tolist(),
                plot_dir / "multi_scale.png", f"Hypotheses per scale, {title}", dpi=ev.dpi,
            )
    err = {k: suite.error_curves[k] for k in HEADLINE if k in suite.error_curves}
    plots.plot_error_recall(err, plot_dir / "error_recall.png", f"Localisation error, {title}",
                            statistic=ev.error_recall_statistic, dpi=ev.dpi)


def _run_info(cfg: DictConfig) -> dict:
    scales = OmegaConf.to_container(cfg.scales, resolve=True)
    return {
        "features": cfg.features.name,
        "scales": scales.get("scales", {}).get("records"),
        "scale_unit": scales.get("unit"),
        "verification": cfg.verification.get("mode"),
        "seed": int(cfg.seed),
        "device": str(cfg.device),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }
