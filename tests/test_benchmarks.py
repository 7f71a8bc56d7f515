"""Every benchmark script runs in its reduced mode, so none of them can rot."""

import os
import subprocess
import sys

import pytest

from mspr_torch.paths import PROJECT_ROOT
from tests.conftest import (
    CORRIDOR_DIR,
    GARDENS_POINT_DIR,
    NORDLAND_DIR,
    needs_extra,
    require_or_skip,
)

SCRIPTS = sorted(p.name for p in (PROJECT_ROOT / "benchmarks").glob("bench_*.py"))

#: Real data each script's --quick mode reads (the others generate theirs, or skip that part).
QUICK_DATA = {
    "bench_accuracy.py": [CORRIDOR_DIR],
    "bench_features.py": [GARDENS_POINT_DIR / "day_left", GARDENS_POINT_DIR / "day_right"],
    "bench_learned_heads.py": [CORRIDOR_DIR],
    "bench_speed.py": [NORDLAND_DIR / "summer", NORDLAND_DIR / "winter"],
}
#: bench_features.py builds every conf/features backbone, EfficientNet-Lite0 included.
QUICK_EXTRAS = {"bench_features.py": "pretrained"}


def test_every_benchmark_is_covered():
    assert {"bench_accuracy.py", "bench_features.py", "bench_gist.py", "bench_heads.py",
            "bench_matching.py", "bench_seqslam.py", "bench_speed.py"} <= set(SCRIPTS)
    assert set(QUICK_DATA) | set(QUICK_EXTRAS) <= set(SCRIPTS), "a script listed above was renamed"


def _script(name: str):
    """A script as a test parameter, skipped without the extra it needs."""
    extra = QUICK_EXTRAS.get(name)
    return pytest.param(name, marks=[needs_extra(extra)] if extra else [])


@pytest.mark.slow
@pytest.mark.parametrize("script", [_script(s) for s in SCRIPTS])
def test_benchmark_quick_mode_runs(script, tmp_path):
    for path in QUICK_DATA.get(script, []):
        require_or_skip(path, f"data of {script} --quick")
    args = [sys.executable, f"benchmarks/{script}", "--quick"]
    if script in ("bench_accuracy.py", "bench_learned_heads.py", "bench_speed.py"):
        args += ["--out", str(tmp_path)]  # not into the checkout's outputs/
    env = {**os.environ, "MPLBACKEND": "Agg", "MSPR_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.run(args, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=900, env=env)
    assert proc.returncode == 0, f"{script} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
    # Each prints figures and the machine/versions that produced them.
    assert "torch" in (proc.stdout + proc.stderr).lower()
