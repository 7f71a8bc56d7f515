"""Every benchmark script runs in its reduced mode, so none of them can rot."""

import os
import subprocess
import sys

import pytest

from mspr_torch.paths import PROJECT_ROOT

SCRIPTS = sorted(p.name for p in (PROJECT_ROOT / "benchmarks").glob("bench_*.py"))


def test_every_benchmark_is_covered():
    assert {"bench_accuracy.py", "bench_features.py", "bench_gist.py", "bench_heads.py",
            "bench_matching.py", "bench_seqslam.py", "bench_speed.py"} <= set(SCRIPTS)


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_benchmark_quick_mode_runs(script, tmp_path):
    args = [sys.executable, f"benchmarks/{script}", "--quick"]
    if script in ("bench_accuracy.py", "bench_speed.py"):
        args += ["--out", str(tmp_path)]
    env = {**os.environ, "MPLBACKEND": "Agg", "MSPR_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.run(args, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=900, env=env)
    assert proc.returncode == 0, f"{script} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    # Each prints figures and the machine/versions that produced them.
    assert "torch" in (proc.stdout + proc.stderr).lower()
