"""The study figures: matplotlib only when one is drawn."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from mspr_torch.studies import StudyRow, plot_study_rows


def test_plot_study_writes_a_png_and_rejects_ragged_series(tmp_path):
    from mspr_torch.eval.plots import plot_study

    lines = {
        "ratio 2": ([1, 2, 3], [0.1, 0.2, 0.3], [0.05, 0.1, 0.2], [0.15, 0.3, 0.4]),
        "ratio 1.19": ([1, 2, 3], [0.1, math.nan, 0.25], [0.05, math.nan, 0.2], [0.2, 0.3, 0.3]),
    }
    path = plot_study(lines, tmp_path / "s.png", ylabel="AUC", baseline=(0.1, 0.05, 0.15))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5_000
    with pytest.raises(ValueError, match="equal-length"):
        plot_study({"bad": ([1, 2], [0.1], [0.1], [0.1])}, tmp_path / "b.png", ylabel="AUC")


def test_study_figures_from_rows_one_per_metric(tmp_path):
    rows = [
        StudyRow(count=c, ratio=2 ** (k / 4), ratio_k=k, sizes=sizes, method=m, status="ok",
                 r100p=0.1 * c, r100p_lo=0.05 * c, r100p_hi=0.15 * c,
                 auc=0.2 * c, auc_lo=0.1 * c, auc_hi=0.3 * c)
        for k, sizes2 in ((4, (6, 12)), (5, (6, 14)))
        for c, sizes in ((1, (6,)), (2, sizes2))
        for m in ("multi_scale", "single_scale")
    ]
    paths = plot_study_rows(rows, tmp_path, title="t", baseline_sizes=(6,), level=0.95)
    assert [p.name for p in paths] == ["study_r100p.png", "study_auc.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5_000


def test_importing_the_studies_package_does_not_load_matplotlib():
    code = "import sys, mspr_torch.studies; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
