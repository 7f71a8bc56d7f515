"""Every metric of the demo run and of ``bench_accuracy.py --quick``, pinned.

The files under ``tests/pinned/`` hold the ``metrics.json`` methods blocks of
``python train.py`` (the demo route, full default training), of ``python train.py
heads=paper`` (the papers' heads, whose figures have not moved since they were the
default) and of
``python benchmarks/bench_accuracy.py --quick`` (Corridor, pixels, 3 epochs). A
change that is meant to leave results alone (a restructuring, a faster kernel with
the same arithmetic) must keep them: on the machine they were recorded on, every
value came out bit-identical across the restructurings since. On another CPU (an AMD
EPYC against the machine they were recorded on) the kernels round differently, and
head training carries that into every later figure: AUC and AP moved by up to 2.2e-5,
thresholds by 1.9e-4 relative, mean errors at 100 % precision by 4.2e-4 (an answer
moving within its tolerance), with every count and recall the same. So counts and
recalls must match exactly (floats within 1e-9 relative); AUC and AP within 2e-4,
mean and median errors within 2e-3 (frames or metres), thresholds within 1e-3
relative: all far below one flipped query (1/597 = 1.7e-3 of recall or AUC on the
demo route, 1/111 on Corridor).

A change that is meant to move results regenerates them with the two commands
above and says why in its commit.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mspr_torch.paths import PROJECT_ROOT, data_root

PINNED = Path(__file__).parent / "pinned"
REL_TOL = 1e-9
#: Per metric (kind, tolerance) where another CPU's rounding shows (see above).
TOLERANCES = {
    "auc": ("abs", 2e-4), "ap": ("abs", 2e-4),
    "mean_error_at_100p": ("abs", 2e-3), "median_error_at_100p": ("abs", 2e-3),
    "threshold_at_100p": ("rel", 1e-3),
}


def _same(key: str, a: object, v: object) -> bool:
    if not (isinstance(v, float) and isinstance(a, float)):
        return a == v
    kind, tol = TOLERANCES.get(key, ("rel", REL_TOL))
    if kind == "abs":
        return math.isclose(a, v, rel_tol=0.0, abs_tol=tol)
    return math.isclose(a, v, rel_tol=tol, abs_tol=0.0)


def _run(args: list[str], cwd: Path) -> None:
    env = {**os.environ, "MPLBACKEND": "Agg", "MSPR_DATA_DIR": str(data_root())}
    proc = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(args)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")


def _compare(got_path: Path, pinned_path: Path) -> None:
    got = json.loads(got_path.read_text())
    want = json.loads(pinned_path.read_text())
    assert got["dataset"] == want["dataset"]
    assert list(got["methods"]) == list(want["methods"]), "methods or their order changed"
    diffs = []
    for method, expected in want["methods"].items():
        actual = got["methods"][method]
        assert set(actual) == set(expected), f"{method}: keys {sorted(actual)} != {sorted(expected)}"
        for key, v in expected.items():
            a = actual[key]
            if not _same(key, a, v):
                diffs.append(f"{method}.{key}: pinned {v!r}, now {a!r}")
    assert not diffs, "pinned metrics changed:\n" + "\n".join(diffs)


@pytest.mark.slow
def test_demo_run_metrics_are_pinned(tmp_path):
    out = tmp_path / "demo"
    _run(["train.py", f"paths.output_dir={out}", "trainer.enable_progress_bar=false",
          "eval.plots=false", f"paths.cache_dir={tmp_path / 'cache'}"], PROJECT_ROOT)
    _compare(out / "metrics.json", PINNED / "demo.json")


@pytest.mark.slow
def test_papers_heads_demo_run_metrics_are_pinned(tmp_path):
    # heads=paper is the published setting: its figures are those the default run gave
    # before the default heads were trained for appearance change, and must stay so
    # (with the query statistics and odometry of that time: offline centring, an exact odometer)
    out = tmp_path / "demo_paper"
    _run(["train.py", "heads=paper", "pipeline.center_per_traverse=offline", "dataset.odometry_scale_error=0",
          f"paths.output_dir={out}", "trainer.enable_progress_bar=false",
          "eval.plots=false", f"paths.cache_dir={tmp_path / 'cache'}"], PROJECT_ROOT)
    _compare(out / "metrics.json", PINNED / "demo_heads_paper.json")


@pytest.mark.slow
def test_bench_accuracy_quick_metrics_are_pinned(tmp_path, corridor_dir):
    out = tmp_path / "quick"
    _run(["benchmarks/bench_accuracy.py", "--quick", "--out", str(out),
          f"paths.cache_dir={tmp_path / 'cache'}"], PROJECT_ROOT)
    _compare(out / "corridor_pixels" / "metrics.json", PINNED / "bench_accuracy_quick_corridor_pixels.json")
