"""End to end: train.py and eval.py on the demo route and on GardensPoint (fast settings)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import pytest

import mspr_torch.pipeline as pipeline
from mspr_torch.pipeline.checkpoints import merge_saved_config, pca_from_state
from mspr_torch.paths import PROJECT_ROOT
from tests.helpers import FAST, compose_config

MS_GP_R100P_FLOOR = 0.65
MS_GP_AUC_FLOOR = 0.85
REQUIRED_METHOD_KEYS = {"recall_at_100p", "auc", "ap", "recall_at_1", "n_queries", "n_with_ground_truth"}
DEMO = ["dataset.n_frames=300"]
PLOTS = ("pr_curves.png", "matches_multi_scale.png", "cost_matrix.png", "multi_scale.png",
         "error_recall.png")


def _metrics(run_dir):
    return json.loads((run_dir / "metrics.json").read_text())


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """One CLI training run on a shortened demo route, as a user types it."""
    out = tmp_path_factory.mktemp("demo")
    cmd = [sys.executable, "train.py", *FAST, *DEMO, f"paths.output_dir={out}",
           f"paths.cache_dir={out / 'cache'}"]
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(cmd, cwd=PROJECT_ROOT, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc.stdout


def test_demo_run_exports_the_contract(demo_run):
    out, stdout = demo_run
    m = _metrics(out)
    assert set(m["dataset"]) >= {"name", "reference", "query", "n_reference", "n_query", "tolerance"}
    assert m["dataset"]["n_reference"] == 300
    for method in ("multi_scale", "single_scale", "nearest_neighbour", "single_scale_best", "seqslam"):
        assert REQUIRED_METHOD_KEYS <= set(m["methods"][method]), method
    assert m["methods"]["single_scale_best"]["window_length"] in (6, 12, 24, 48, 96)
    for name in PLOTS:
        assert (out / "plots" / name).stat().st_size > 10_000, name
    header = (out / "pr_curves.csv").read_text().splitlines()[0]
    assert header == "method,threshold,precision,recall"
    rows = list(csv.DictReader((out / "matches.csv").open()))
    assert list(rows[0]) == ["method", "query", "reference", "cost", "correct", "speed"]
    # sequence methods report the speed each answer was matched at; single frames none
    ms = [float(r["speed"]) for r in rows if r["method"] == "multi_scale" and r["speed"]]
    assert ms and 0.5 < sorted(ms)[len(ms) // 2] < 2.0  # the demo query drives at 0.7-1.3x
    assert all(r["speed"] == "" for r in rows if r["method"] == "nearest_neighbour")
    assert (out / "plots" / "speed.png").stat().st_size > 10_000
    assert (out / "heads.ckpt").is_file()
    assert "multi_scale" in stdout and "R@100P" in stdout


def test_eval_reproduces_train_metrics(demo_run, tmp_path):
    out, _ = demo_run
    cmd = [sys.executable, "eval.py", f"checkpoint={out}", *DEMO, f"paths.output_dir={tmp_path}",
           f"paths.cache_dir={out / 'cache'}", "eval.plots=false"]
    proc = subprocess.run(cmd, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    trained, evaluated = _metrics(out)["methods"], _metrics(tmp_path)["methods"]
    assert set(trained) == set(evaluated)
    for method in trained:
        for key in REQUIRED_METHOD_KEYS:
            assert evaluated[method][key] == pytest.approx(trained[method][key], abs=1e-9), (method, key)


def test_eval_refuses_other_scale_set(tmp_path):
    saved = compose_config("train", [], tmp_path)
    asked = compose_config("eval", ["checkpoint=unused", "scales=paper"], tmp_path)
    with pytest.raises(ValueError, match=r"scales=\[6, 12, 24, 48, 96\] frames.*scales="):
        merge_saved_config(asked, saved, tmp_path / "heads.ckpt", overridden={"scales"})
    # Without an explicit override the checkpoint's scales are used.
    merged = merge_saved_config(asked, saved, tmp_path / "heads.ckpt", overridden=set())
    assert merged.scales == saved.scales


def test_demo_multi_scale_beats_single_scale_and_nearest_neighbour(demo_run):
    # The demo route is built with look-alike stretches and a dusk query at another speed:
    # single frames and the 6-frame window alone answer wrongly all along, the verified
    # multi-scale hypotheses almost never. Measured on this short, fast-trained run
    # (causal statistics): wrong answers 1 / 37 / 64 of ~295 (multi_scale / single_scale /
    # nearest_neighbour), AUC 0.966 / 0.814 / 0.653. R@100P is not compared here: it is
    # set by multi_scale's single wrong answer (an aliased motif, frame 76), which causal
    # centring makes the 3rd most confident (R@100P 0.010; offline ranks it 108th, 0.361).
    out = demo_run[0]
    m = _metrics(out)["methods"]
    wrong = _wrong_answers(out / "matches.csv")
    assert wrong["multi_scale"] <= 3
    assert wrong["multi_scale"] * 10 <= min(wrong["single_scale"], wrong["nearest_neighbour"])
    assert m["multi_scale"]["auc"] > m["single_scale"]["auc"] + 0.1
    assert m["multi_scale"]["auc"] > m["nearest_neighbour"]["auc"] + 0.1


def _wrong_answers(matches_csv) -> dict[str, int]:
    """Per method, the answered query frames whose answer is not in the ground truth."""
    import csv

    wrong: dict[str, int] = {}
    with open(matches_csv, newline="") as f:
        for row in csv.DictReader(f):
            answered = row["reference"] != "-1"
            wrong[row["method"]] = wrong.get(row["method"], 0) + int(answered and row["correct"] == "0")
    return wrong


def test_gardens_point_end_to_end(gardens_point_dir, tmp_path):
    cfg = compose_config("train", [*FAST, "features=pixels", "dataset=gardens_point", "dataset.reference=day_left",
                                   "dataset.query=day_right", "eval.plots=false",
                                   f"paths.cache_dir={tmp_path / 'cache'}"], tmp_path)
    pipeline.train(cfg)
    m = _metrics(tmp_path)["methods"]
    # Measured with these fast settings (pixels 48x64, PCA 32, 4 epochs): multi_scale
    # R@100P 0.795 / AUC 0.925, best single window (S=24) 0.415 / 0.805, smallest
    # scale 0.02 / 0.46, nearest neighbour 0.05 / 0.31. Floors sit well below the
    # measurement (seed, BLAS and training-order differences); the ordering is what
    # the method claims on this pair.
    assert m["multi_scale"]["recall_at_100p"] >= MS_GP_R100P_FLOOR
    assert m["multi_scale"]["auc"] >= MS_GP_AUC_FLOOR
    assert m["multi_scale"]["auc"] > m["single_scale"]["auc"]
    assert m["multi_scale"]["auc"] > m["nearest_neighbour"]["auc"]
    assert m["multi_scale"]["auc"] > m["single_scale_best"]["auc"]
