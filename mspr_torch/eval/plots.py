"""Figures of an evaluation: PR curves, matches against ground truth, cost matrices, scales.

The only module that imports matplotlib. Figures are drawn on the Agg canvas
without pyplot (no global state, nothing left open) and saved atomically as PNG
through :func:`mspr_torch.files.atomic_open`. Query frames are on the x axis
and reference frames on the y axis in every match plot, as in the figures of Chen,
Jacobson, Milford et al. (2014-2016); the multi-scale panels follow their per-query
hypothesis plots (one row per scale, the final choice on top).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
import torch
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from mspr_torch.eval.curves import ErrorRecallCurve, PRCurve
from mspr_torch.files import atomic_open
from mspr_torch.eval.metrics import (
    auc,
    correct_matches,
    pr_curve,
    recall_at_100p,
    threshold_at_100p,
)
from mspr_torch.match import Match

DPI = 120
MAX_MATRIX_PIXELS = 1_000_000
_COLORS = matplotlib.colormaps["tab10"].colors
_TP, _FP, _MISS, _REJ = "#2ca02c", "#d62728", "#1f77b4", "#7f7f7f"


def plot_pr_curves(
    curves: Mapping[str, PRCurve],
    path: str | Path,
    title: str = "Precision-recall",
    *,
    dpi: int = DPI,
) -> Path:
    """All methods' precision-recall curves; the legend gives R@100P and AUC.

    Args:
        curves: per method its :class:`PRCurve`.
        path: destination PNG.
        title: figure title.
        dpi: resolution.

    Returns:
        ``path``.
    """
    _check_not_empty(curves, "curves")
    fig, ax = _figure_with_axes((6.4, 4.8))
    for i, (name, curve) in enumerate(curves.items()):
        if not isinstance(curve, PRCurve):
            raise ValueError(f"curves[{name!r}] must be a PRCurve, got {type(curve).__name__}")
        color = _COLORS[i % len(_COLORS)]
        r100 = recall_at_100p(curve)
        ax.plot(
            curve.recall.numpy(),
            curve.precision.numpy(),
            color=color,
            lw=1.6,
            label=f"{name}  (R@100P {r100:.3f}, AUC {auc(curve):.3f})",
        )
        ax.plot([r100], [1.0], "o", color=color, ms=6, mec="white", mew=1.0, zorder=3)
    ax.set(xlim=(0, 1), ylim=(0, 1.03), xlabel="recall", ylabel="precision", title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8, title="method  (dot: 100 % precision)",
              title_fontsize=8)
    return _save(fig, path, dpi)


def plot_ground_truth(
    match: Match,
    ground_truth: torch.Tensor,
    path: str | Path,
    title: str = "Matches",
    *,
    threshold: float | None = None,
    max_pixels: int = MAX_MATRIX_PIXELS,
    dpi: int = DPI,
) -> Path:
    """Matched reference frame against query frame, coloured by outcome at one threshold.

    Accepted (cost <= threshold) correct matches are true positives, accepted wrong
    ones false positives; rejected correct and rejected wrong hypotheses and
    unanswered frames are misses. The ground-truth set is drawn faintly behind.

    Args:
        match: Q hypotheses.
        ground_truth: (Q, R) bool.
        path: destination PNG.
        title: figure title.
        threshold: cost threshold; default the 100 %-precision operating point.
        max_pixels: the ground-truth image is max-pooled to at most this many pixels.
        dpi: resolution.

    Returns:
        ``path``.
    """
    correct = correct_matches(match, ground_truth).numpy()  # checks the inputs
    curve = pr_curve(match, ground_truth)
    at_100p = threshold is None
    tau = threshold_at_100p(curve) if at_100p else float(threshold)
    index = match.index.detach().cpu().long().numpy()
    cost = match.cost.detach().cpu().double().numpy()
    answered = index >= 0
    accepted = answered & (cost <= tau)
    n_q, n_r = ground_truth.shape
    fig, ax = _figure_with_axes((7.2, 6.0))
    gt_img, _ = _downsample(ground_truth.detach().cpu().T, max_pixels, "max")  # (R, Q)
    ax.imshow(
        gt_img, cmap="Greys", vmin=0, vmax=3, origin="lower", aspect="auto",
        extent=(-0.5, n_q - 0.5, -0.5, n_r - 0.5), interpolation="nearest",
    )
    size = float(np.clip(3000 / max(n_q, 1), 3, 30))
    q = np.arange(n_q)
    groups = [
        (accepted & correct, "accepted, correct (TP)", {"marker": "o", "c": _TP}),
        (accepted & ~correct, "accepted, wrong (FP)", {"marker": "X", "c": _FP}),
        (answered & ~accepted & correct, "rejected, correct (miss)",
         {"marker": "o", "facecolors": "none", "edgecolors": _MISS}),
        (answered & ~accepted & ~correct, "rejected, wrong", {"marker": "x", "c": _REJ}),
    ]
    for mask, label, style in groups:
        ax.scatter(q[mask], index[mask], s=size, lw=0.8, label=f"{label}: {int(mask.sum())}",
                   **style)
    missing = ~answered
    ax.scatter(q[missing], np.full(int(missing.sum()), 0.01), s=size, marker="|", c=_REJ,
               transform=ax.get_xaxis_transform(), clip_on=False,
               label=f"unanswered (miss): {int(missing.sum())}")
    handles, labels = ax.get_legend_handles_labels()
    handles.append(Patch(color="0.8", label="ground truth"))
    ax.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.9)
    ax.set(xlim=(-0.5, n_q - 0.5), ylim=(-0.5, n_r - 0.5), xlabel="query frame",
           ylabel="matched reference frame")
    where = "100 % precision" if at_100p else "given threshold"
    tau_text = "nothing accepted" if math.isinf(tau) and tau < 0 else f"cost <= {tau:.4g}"
    ax.set_title(f"{title}\n{where}: {tau_text}", fontsize=10)
    return _save(fig, path, dpi)


def plot_cost_matrix(
    cost: torch.Tensor,
    path: str | Path,
    matches: Mapping[str, torch.Tensor] | None = None,
    title: str = "Cost matrix",
    *,
    query_offset: int = 0,
    reference_offset: int = 0,
    max_pixels: int = MAX_MATRIX_PIXELS,
    dpi: int = DPI,
) -> Path:
    """Image of a (sequence) cost matrix, query frames on x, with matches overlaid.

    Large matrices are min-pooled for display (the low-cost path stays visible);
    the colour range spans the 2nd-98th percentile of the finite costs.

    Args:
        cost: (Q', R') costs, lower = better; NaN/inf drawn grey.
        path: destination PNG.
        matches: per method a (Q,) long matched reference frame per query frame, -1 =
            none, in frame coordinates.
        title: figure title.
        query_offset: query frame of row 0 of ``cost`` (e.g. a sequence window's start).
        reference_offset: reference frame of column 0 of ``cost``.
        max_pixels: display budget of the image.
        dpi: resolution.

    Returns:
        ``path``.
    """
    if not isinstance(cost, torch.Tensor) or cost.ndim != 2 or min(cost.shape) == 0:
        got = tuple(cost.shape) if hasattr(cost, "shape") else type(cost).__name__
        raise ValueError(f"cost must be a non-empty (Q', R') tensor, got {got}")
    cost = cost.detach().cpu().float()
    cost = torch.where(torch.isfinite(cost), cost, math.nan)  # drawn grey
    n_rows, n_cols = cost.shape
    img, _ = _downsample(cost.T, max_pixels, "min")  # (R', Q') image: y = reference
    finite = img[np.isfinite(img)]
    vmin, vmax = np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0)
    fig, ax = _figure_with_axes((7.2, 6.0))
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.75")
    extent = (query_offset - 0.5, query_offset + n_rows - 0.5,
              reference_offset - 0.5, reference_offset + n_cols - 0.5)
    im = ax.imshow(img, cmap=cmap, vmin=vmin, vmax=max(vmax, vmin + 1e-12), origin="lower",
                   aspect="auto", extent=extent, interpolation="nearest")
    fig.colorbar(im, ax=ax, label="cost (lower = better)", fraction=0.046, pad=0.03)
    markers = "o^sDvP*"
    for i, (name, index) in enumerate((matches or {}).items()):
        index = torch.as_tensor(index).detach().cpu()
        if index.ndim != 1 or index.is_floating_point():
            raise ValueError(
                f"matches[{name!r}] must be a (Q,) integer tensor, got {tuple(index.shape)} "
                f"{index.dtype}"
            )
        index = index.long().numpy()
        q = np.nonzero(index >= 0)[0]
        size = float(np.clip(2000 / max(len(index), 1), 2, 25))
        ax.scatter(q, index[q], s=size, marker=markers[i % len(markers)], lw=0.5,
                   facecolors="none", edgecolors=_COLORS[(i + 1) % len(_COLORS)], label=name)
    if matches:
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    ax.set(xlim=extent[:2], ylim=extent[2:], xlabel="query frame", ylabel="reference frame",
           title=title)
    return _save(fig, path, dpi)


def plot_multi_scale(
    per_scale_index: Mapping[str, torch.Tensor],
    final_index: torch.Tensor,
    ground_truth: torch.Tensor,
    query_ids: Sequence[int],
    path: str | Path,
    title: str = "Hypotheses per scale",
    *,
    dpi: int = DPI,
) -> Path:
    """For a few query frames, each scale's hypothesis and the final choice.

    One panel per query frame: one row per scale (coarse to fine in the given order),
    x = reference frame; a marker per scale hypothesis (green correct, red wrong),
    a star for the final choice on the top row, the ground-truth set as a band.

    Args:
        per_scale_index: per scale name (e.g. ``"s96"``) a (Q,) long hypothesis, -1 = none.
        final_index: (Q,) long, the chosen reference frame, -1 = none.
        ground_truth: (Q, R) bool.
        query_ids: the query frames to show (a handful).
        path: destination PNG.
        title: figure title.
        dpi: resolution.

    Returns:
        ``path``.
    """
    if not isinstance(ground_truth, torch.Tensor) or ground_truth.dtype != torch.bool \
            or ground_truth.ndim != 2:
        raise ValueError("ground_truth must be a (Q, R) bool tensor")
    gt = ground_truth.detach().cpu().numpy()
    n_q, n_r = gt.shape
    if not per_scale_index:
        raise ValueError("per_scale_index is empty; give at least one scale")
    rows = {name: _index_array(idx, n_q, n_r, f"per_scale_index[{name!r}]")
            for name, idx in per_scale_index.items()}
    final = _index_array(final_index, n_q, n_r, "final_index")
    query_ids = [int(q) for q in query_ids]
    if not query_ids or any(not 0 <= q < n_q for q in query_ids):
        raise ValueError(f"query_ids must be a non-empty list of frames in 0..{n_q - 1}, "
                         f"got {query_ids}")
    names = list(rows)
    n_cols = min(3, len(query_ids))
    n_rows = math.ceil(len(query_ids) / n_cols)
    fig = _figure((4.0 * n_cols, 0.45 * (len(names) + 1) * n_rows + 1.2 * n_rows + 0.6))
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    for ax in axes.flat[len(query_ids):]:
        ax.set_visible(False)
    for ax, q in zip(axes.flat, query_ids):
        refs = np.nonzero(gt[q])[0]
        for start, stop in _runs(refs):
            ax.axvspan(start - 0.5, stop + 0.5, color=_TP, alpha=0.15, lw=0)
        shown = list(refs)
        for y, name in enumerate(names):
            r = rows[name][q]
            if r < 0:
                ax.text(0.5, y, "no hypothesis", transform=ax.get_yaxis_transform(),
                        ha="center", va="center", fontsize=7, color=_REJ)
                continue
            ax.plot([r], [y], "o", ms=6, color=_TP if gt[q, r] else _FP)
            shown.append(r)
        r = final[q]
        if r >= 0:
            ax.plot([r], [len(names)], "*", ms=13, color=_TP if gt[q, r] else _FP, mec="k",
                    mew=0.6)
            shown.append(r)
        else:
            ax.text(0.5, len(names), "no answer", transform=ax.get_yaxis_transform(),
                    ha="center", va="center", fontsize=7, color=_REJ)
        lo, hi = (min(shown), max(shown)) if shown else (0, n_r - 1)
        pad = max(5.0, 0.1 * (hi - lo))
        ax.set_xlim(max(-0.5, lo - pad), min(n_r - 0.5, hi + pad))
        ax.set_ylim(-0.6, len(names) + 0.6)
        ax.set_yticks(range(len(names) + 1), names + ["final"], fontsize=8)
        ax.tick_params(axis="x", labelsize=8)
        ax.grid(axis="x", alpha=0.3)
        ax.set_title(f"query frame {q}" + ("" if refs.size else " (no ground truth)"), fontsize=9)
        ax.set_xlabel("reference frame", fontsize=8)
    legend = [
        Line2D([], [], marker="o", ls="", color=_TP, label="correct hypothesis"),
        Line2D([], [], marker="o", ls="", color=_FP, label="wrong hypothesis"),
        Line2D([], [], marker="*", ls="", ms=11, color="0.5", mec="k", mew=0.6,
               label="final choice"),
        Patch(color=_TP, alpha=0.15, label="ground truth"),
    ]
    fig.suptitle(title, fontsize=11)
    fig.legend(handles=legend, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return _save(fig, path, dpi, tight=False)


def plot_error_recall(
    curves: Mapping[str, ErrorRecallCurve],
    path: str | Path,
    title: str = "Localisation error vs recall",
    *,
    statistic: str = "both",
    dpi: int = DPI,
) -> Path:
    """Error of the accepted matches against recall for every method.

    Args:
        curves: per method its :class:`ErrorRecallCurve` (all in the same unit).
        path: destination PNG.
        title: figure title.
        statistic: ``"median"``, ``"mean"`` or ``"both"`` (median solid, mean dashed).
        dpi: resolution.

    Returns:
        ``path``; a dot marks each method's 100 %-precision point.
    """
    if statistic not in ("median", "mean", "both"):
        raise ValueError(f"statistic must be 'median', 'mean' or 'both', got {statistic!r}")
    _check_not_empty(curves, "curves")
    units = {c.unit for c in curves.values()}
    if len(units) != 1:
        raise ValueError(f"all curves must share one error unit, got {sorted(units)}")
    fig, ax = _figure_with_axes((6.4, 4.8))
    for i, (name, curve) in enumerate(curves.items()):
        color = _COLORS[i % len(_COLORS)]
        recall = curve.recall.numpy()
        stats = {"median": curve.median_error.numpy(), "mean": curve.mean_error.numpy()}
        shown = ["median", "mean"] if statistic == "both" else [statistic]
        for stat in shown:
            ls = "--" if stat == "mean" and statistic == "both" else "-"
            label = f"{name} ({stat})" if statistic == "both" else name
            ax.plot(recall, stats[stat], ls=ls, color=color, lw=1.5, label=label)
        full = np.nonzero(curve.precision.numpy() == 1.0)[0]
        if full.size:
            j = full[-1]
            ax.plot([recall[j]], [stats[shown[0]][j]], "o", color=color, mec="white", ms=6,
                    zorder=3)
    unit = units.pop()
    ylabel = {"both": "error", "median": "median error", "mean": "mean error"}[statistic]
    ax.set(xlim=(0, 1), xlabel="recall", ylabel=f"{ylabel} of accepted matches ({unit})",
           title=title)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8, title="dot: 100 % precision", title_fontsize=8)
    return _save(fig, path, dpi)


def plot_speed(
    speeds: Mapping[str, torch.Tensor],
    path: str | Path,
    title: str = "Speed of the query",
    *,
    true_speed: torch.Tensor | None = None,
    dpi: int = DPI,
) -> Path:
    """Each method's matched speed per query frame, beside the true speed when known.

    Args:
        speeds: per method (Q,) float speeds, reference frames per query frame (NaN
            where it gave no answer).
        path: destination PNG.
        title: figure title.
        true_speed: optional (Q,) speed from the ground truth (NaN where unknown).
        dpi: resolution.

    Returns:
        ``path``.
    """
    _check_not_empty(speeds, "speeds")
    fig, ax = _figure_with_axes((8.0, 3.6))
    if true_speed is not None:
        ax.plot(true_speed.double().cpu().numpy(), color="black", lw=2.0, alpha=0.5, label="true (ground truth)")
    for i, (name, speed) in enumerate(speeds.items()):
        ax.plot(speed.double().cpu().numpy(), ".", ms=2.5, color=_COLORS[i % len(_COLORS)], label=name)
    ax.set(xlabel="query frame", ylabel="reference frames per query frame", title=title)
    ax.set_yscale("log", base=2)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="best", fontsize=8, markerscale=3)
    return _save(fig, path, dpi)


def _figure(size: tuple[float, float]) -> Figure:
    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    return fig


def _figure_with_axes(size: tuple[float, float]) -> tuple[Figure, Axes]:
    """A figure of ``size`` inches holding one axes."""
    fig = _figure(size)
    return fig, fig.add_subplot()


def _check_not_empty(items: Mapping, name: str) -> None:
    if not items:
        raise ValueError(f"{name} is empty; nothing to plot")


def _save(fig: Figure, path: str | Path, dpi: int, tight: bool = True) -> Path:
    if tight:
        fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=dpi)
    return Path(path)


def _downsample(mat: torch.Tensor, max_pixels: int, reduce: str) -> tuple[np.ndarray, int]:
    """Pool an (H, W) matrix by an integer factor to at most ``max_pixels`` pixels.

    Bool matrices are pooled with "any"; float ones with min or max ignoring NaN
    (a block of NaN stays NaN). Returns the pooled array and the factor.
    """
    if max_pixels < 1:
        raise ValueError(f"max_pixels must be >= 1, got {max_pixels}")
    h, w = mat.shape
    factor = max(1, math.ceil(math.sqrt(h * w / max_pixels)))
    while math.ceil(h / factor) * math.ceil(w / factor) > max_pixels:
        factor += 1
    if factor == 1:
        return (mat.float() if mat.dtype == torch.bool else mat).numpy(), 1
    hp, wp = math.ceil(h / factor) * factor, math.ceil(w / factor) * factor
    if mat.dtype == torch.bool:
        padded = mat.new_zeros(hp, wp)
        padded[:h, :w] = mat
        blocks = padded.view(hp // factor, factor, wp // factor, factor)  # (h', f, w', f)
        return blocks.any(dim=3).any(dim=1).float().numpy(), factor
    fill = math.inf if reduce == "min" else -math.inf
    padded = mat.new_full((hp, wp), fill)
    padded[:h, :w] = torch.where(torch.isnan(mat), fill, mat)
    blocks = padded.view(hp // factor, factor, wp // factor, factor)  # (h', f, w', f)
    pooled = blocks.amin(dim=(1, 3)) if reduce == "min" else blocks.amax(dim=(1, 3))
    return torch.where(pooled == fill, math.nan, pooled).numpy(), factor


def _index_array(index: torch.Tensor, n_q: int, n_r: int, name: str) -> np.ndarray:
    index = torch.as_tensor(index).detach().cpu()
    if index.shape != (n_q,) or index.is_floating_point():
        raise ValueError(f"{name} must be a ({n_q},) integer tensor, got {tuple(index.shape)} "
                         f"{index.dtype}")
    if ((index < -1) | (index >= n_r)).any():
        raise ValueError(f"{name} must hold -1 or reference frames in 0..{n_r - 1}")
    return index.long().numpy()


def _runs(values: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous runs (start, stop inclusive) of sorted integers."""
    if values.size == 0:
        return []
    breaks = np.nonzero(np.diff(values) > 1)[0]
    starts = np.concatenate([[values[0]], values[breaks + 1]])
    stops = np.concatenate([values[breaks], [values[-1]]])
    return list(zip(starts.tolist(), stops.tolist()))


def plot_study(
    lines: Mapping[str, tuple[Sequence[float], Sequence[float], Sequence[float], Sequence[float]]],
    path: str | Path,
    *,
    ylabel: str,
    title: str = "Parameter study",
    xlabel: str = "number of scales",
    baseline: tuple[float, float, float] | None = None,
    baseline_label: str = "single scale",
    dpi: int = DPI,
) -> Path:
    """A metric against a study parameter, one line per series, with interval error bars.

    Args:
        lines: per series label (e.g. ``"ratio 2^(1/4)"``) four equal-length sequences
            ``(x, value, lo, hi)``: parameter values (e.g. numbers of scales), the
            estimate and its interval; NaN values are left out.
        path: destination PNG.
        ylabel: metric name for the y axis.
        title: figure title.
        xlabel: parameter name for the x axis.
        baseline: ``(value, lo, hi)`` of a reference drawn as a dashed line over a
            shaded interval, or None.
        baseline_label: its legend entry.
        dpi: resolution.

    Returns:
        ``path``.
    """
    _check_not_empty(lines, "lines")
    fig, ax = _figure_with_axes((6.4, 4.8))
    n = len(lines)
    for i, (label, series) in enumerate(lines.items()):
        if len(series) != 4 or len({len(s) for s in series}) != 1:
            raise ValueError(
                f"lines[{label!r}] must be four equal-length sequences (x, value, lo, hi)"
            )
        x, y, lo, hi = (np.asarray(s, dtype=np.float64) for s in series)
        keep = ~(np.isnan(x) | np.isnan(y))
        if not keep.any():
            continue
        x, y, lo, hi = x[keep], y[keep], lo[keep], hi[keep]
        lo, hi = np.where(np.isnan(lo), y, lo), np.where(np.isnan(hi), y, hi)
        # small horizontal shifts so that the error bars of different series do not overlap
        shift = (i - (n - 1) / 2) * 0.06
        ax.errorbar(x + shift, y, yerr=np.stack([y - lo, hi - y]).clip(min=0), fmt="o-",
                    color=_COLORS[i % len(_COLORS)], lw=1.4, ms=4, capsize=3, label=label)
    if baseline is not None:
        value, lo, hi = baseline
        ax.axhline(value, color="k", ls="--", lw=1.0, label=baseline_label)
        if math.isfinite(lo) and math.isfinite(hi):
            ax.axhspan(lo, hi, color="k", alpha=0.08, lw=0)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.set_ylim(bottom=0)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path, dpi)


def plot_live_matches(
    frames: Sequence[int], refs: Sequence[int], accepted: Sequence[bool], n_ref: int, path: str | Path,
    *, dpi: int = 90,
) -> Path:
    """The streaming localiser's answers so far: matched reference frame per query frame.

    Args:
        frames: query frame numbers. refs: their best reference frames.
        accepted: whether each answer passed the localiser's threshold (others grey).
        n_ref: R, the y range. path: PNG file (written atomically).
    """
    fig, ax = _figure_with_axes((7.0, 4.0))
    f, r, a = np.asarray(frames), np.asarray(refs), np.asarray(accepted, dtype=bool)
    ax.scatter(f[a], r[a], s=4, c=_TP, label="answer")
    if (~a).any():
        ax.scatter(f[~a], r[~a], s=4, c=_REJ, label="below threshold")
    ax.set_xlabel("query frame")
    ax.set_ylabel("reference frame")
    ax.set_ylim(-0.5, n_ref - 0.5)
    ax.set_title(f"live localisation: {len(f)} frames")
    if len(f):
        ax.legend(loc="upper left", fontsize=8, markerscale=3)
    return _save(fig, path, dpi)
