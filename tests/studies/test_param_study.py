"""The parameter-study experiment, end to end in its quick mode."""

from __future__ import annotations

import csv
import importlib.util

import pytest

from mspr_torch.paths import PROJECT_ROOT


def _driver():
    spec = importlib.util.spec_from_file_location(
        "param_study", PROJECT_ROOT / "experiments" / "param_study.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_driver_quick_mode_end_to_end_and_reuses_finished_runs(tmp_path, monkeypatch):
    driver = _driver()
    argv = [
        "--quick",
        "--counts",
        "1,2,6",
        "--out",
        str(tmp_path / "study"),
        "dataset=synthetic",
        "dataset.n_frames=150",
        f"paths.cache_dir={tmp_path / 'cache'}",
    ]
    out = driver.main(argv)
    with open(out / "study.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 3 * len(driver.METHODS)  # counts 1, 2, 6 x ratio 2 x methods
    by = {(t["count"], t["method"]): t for t in table}
    # the shorter traverse (the query, driven faster in places) bounds the route length
    assert by["6", "multi_scale"]["status"].startswith("n/a (longest scale 192 > route length 1")
    assert not (out / "runs" / "seed0_s6-12-24-48-96-192").exists()  # skipped, never run
    ok = [t for t in table if t["status"] == "ok"]
    assert len(ok) == 2 * len(driver.METHODS)
    for t in ok:
        assert float(t["r100p_lo"]) <= float(t["r100p"]) <= float(t["r100p_hi"])
        assert float(t["auc_lo"]) <= float(t["auc"]) <= float(t["auc_hi"])
        assert int(t["n_queries"]) > 100
    assert by["1", "single_scale"]["p_auc"] == ""  # the baseline itself
    assert 0 <= float(by["2", "multi_scale"]["p_auc"]) <= 1
    assert "## R@100P, multi_scale" in (out / "study.md").read_text()
    for name in ("study_r100p.png", "study_auc.png"):
        assert (out / name).stat().st_size > 5_000

    def no_training(cfg):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(driver.pipeline, "train", no_training)
    again = driver.main(argv + ["--no-plots"])
    with open(again / "study.csv", newline="") as f:
        assert list(csv.DictReader(f)) == table
