"""Each figure is a readable PNG of the expected size, written atomically."""

from __future__ import annotations

import math
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
from matplotlib.figure import Figure

from mspr_torch.eval import error_recall, pr_curve
from mspr_torch.eval.plots import (
    _downsample,
    plot_cost_matrix,
    plot_error_recall,
    plot_ground_truth,
    plot_multi_scale,
    plot_pr_curves,
)
from mspr_torch.match import Match

N = 40
Q = torch.arange(N)
GT = (Q[:, None] - Q[None, :]).abs() <= 1
GT[10:13] = False  # frames without ground truth


def _match(seed: int, p_correct: float) -> Match:
    g = torch.Generator().manual_seed(seed)
    ok = torch.rand(N, generator=g) < p_correct
    index = torch.where(ok, Q, torch.randint(0, N, (N,), generator=g))
    index[:2] = -1
    cost = torch.rand(N, generator=g) + (~ok).float() * 0.5
    return Match(index, torch.where(index >= 0, cost, math.inf))


MATCHES = {"multi_scale": _match(0, 0.8), "nearest_neighbour": _match(1, 0.4)}


def _read(path, min_hw: tuple[int, int], max_hw: tuple[int, int]) -> np.ndarray:
    assert path.is_file() and path.stat().st_size > 5_000
    img = cv2.imread(str(path))
    assert img is not None and img.ndim == 3
    h, w = img.shape[:2]
    assert min_hw[0] <= h <= max_hw[0] and min_hw[1] <= w <= max_hw[1], (h, w)
    assert img.std() > 10  # not a blank canvas
    assert [p.name for p in path.parent.iterdir() if p.name.startswith(".")] == []
    return img


def test_only_plots_imports_matplotlib_and_never_pyplot() -> None:
    code = (
        "import sys, mspr_torch.eval; assert 'matplotlib' not in sys.modules; "
        "import mspr_torch.eval.plots; assert 'matplotlib' in sys.modules; "
        "assert 'matplotlib.pyplot' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_plot_pr_curves(tmp_path) -> None:
    curves = {name: pr_curve(m, GT) for name, m in MATCHES.items()}
    path = plot_pr_curves(curves, tmp_path / "pr.png", "PR on a toy route")
    _read(path, (500, 700), (640, 840))
    with pytest.raises(ValueError, match="empty"):
        plot_pr_curves({}, tmp_path / "x.png")


def test_plot_ground_truth(tmp_path) -> None:
    path = plot_ground_truth(MATCHES["multi_scale"], GT, tmp_path / "gt.png", "multi_scale")
    _read(path, (620, 800), (780, 960))
    # an explicit threshold, and a ground-truth image pooled to a few pixels
    plot_ground_truth(MATCHES["nearest_neighbour"], GT, tmp_path / "gt2.png", threshold=0.9,
                      max_pixels=100)
    _read(tmp_path / "gt2.png", (620, 800), (780, 960))
    with pytest.raises(ValueError, match="NaN"):
        plot_ground_truth(Match(Q, torch.full((N,), math.nan)), GT, tmp_path / "bad.png")
    assert not (tmp_path / "bad.png").exists()


def test_plot_cost_matrix(tmp_path) -> None:
    cost = torch.cdist(Q[:, None].float(), Q[:, None].float())[4:, 4:]  # (36, 36) window cost
    cost[0, 0] = math.inf
    path = plot_cost_matrix(
        cost, tmp_path / "cost.png", {n: m.index for n, m in MATCHES.items()}, "cost",
        query_offset=4, reference_offset=4, max_pixels=300,
    )
    _read(path, (620, 800), (780, 960))
    with pytest.raises(ValueError, match="Q', R'"):
        plot_cost_matrix(torch.zeros(3), tmp_path / "x.png")


def test_plot_multi_scale(tmp_path) -> None:
    per_scale = {"s24": MATCHES["nearest_neighbour"].index, "s12": MATCHES["multi_scale"].index,
                 "s6": Q.roll(1)}
    path = plot_multi_scale(per_scale, MATCHES["multi_scale"].index, GT, [0, 5, 11, 20, 39],
                            tmp_path / "ms.png")
    _read(path, (400, 1300), (900, 1600))
    with pytest.raises(ValueError, match="query_ids"):
        plot_multi_scale(per_scale, Q, GT, [N], tmp_path / "x.png")
    with pytest.raises(ValueError, match="final_index"):
        plot_multi_scale(per_scale, Q[:5], GT, [0], tmp_path / "x.png")


def test_plot_error_recall(tmp_path) -> None:
    curves = {name: error_recall(m, GT) for name, m in MATCHES.items()}
    for stat in ("both", "median", "mean"):
        _read(plot_error_recall(curves, tmp_path / f"er_{stat}.png", statistic=stat),
              (500, 700), (640, 840))
    with pytest.raises(ValueError, match="statistic"):
        plot_error_recall(curves, tmp_path / "x.png", statistic="p90")


def test_failed_savefig_leaves_no_file(tmp_path, monkeypatch) -> None:
    target = tmp_path / "pr.png"
    target.write_bytes(b"previous figure")

    def broken(self, f, **kwargs):
        f.write(b"\x89PNG half")
        raise RuntimeError("disk full")

    monkeypatch.setattr(Figure, "savefig", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        plot_pr_curves({"a": pr_curve(MATCHES["multi_scale"], GT)}, target)
    with pytest.raises(RuntimeError, match="disk full"):
        plot_ground_truth(MATCHES["multi_scale"], GT, tmp_path / "new.png")
    assert target.read_bytes() == b"previous figure"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pr.png"]


def test_downsample_keeps_minimum_and_maximum() -> None:
    mat = torch.full((10, 10), 5.0)
    mat[3, 7] = -1.0
    mat[0, 0] = math.nan
    low, factor = _downsample(mat, 25, "min")
    assert factor == 2 and low.shape == (5, 5)
    assert low[1, 3] == -1.0 and low.min() == -1.0 and low[0, 0] == 5.0  # NaN ignored
    mask = torch.zeros(9, 9, dtype=torch.bool)
    mask[8, 8] = True
    high, _ = _downsample(mask, 9, "max")
    assert high.shape == (3, 3) and high[2, 2] == 1.0 and high.sum() == 1.0
    all_nan, _ = _downsample(torch.full((4, 4), math.nan), 4, "min")
    assert np.isnan(all_nan).all()
