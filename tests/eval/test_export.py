"""Atomic export: metrics.json, CSV columns, console table, and no partial files."""

from __future__ import annotations

import csv
import json
import math
import os

import pytest
import torch

from mspr_torch.files import atomic_open
from mspr_torch.eval import (
    evaluate_match,
    format_table,
    pr_curve,
    write_matches_csv,
    write_metrics_json,
    write_pr_curves_csv,
)
from mspr_torch.match import Match

DATASET = {
    "name": "synthetic",
    "reference": "day",
    "query": "night",
    "n_reference": 4,
    "n_query": 4,
    "tolerance": {"frames": 0},
}
GT = torch.eye(4, dtype=torch.bool)
MATCHES = {
    "multi_scale": Match(torch.tensor([0, 1, 2, 3]), torch.tensor([0.1, 0.2, 0.3, 0.4])),
    "single_scale": Match(torch.tensor([0, 2, -1, 3]), torch.tensor([0.1, 0.2, math.inf, 0.4])),
    "nearest_neighbour": Match(torch.tensor([1, 2, 3, 0]), torch.tensor([0.3, 0.2, 0.1, 0.4])),
}


def _leftovers(folder) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


def test_metrics_json_layout(tmp_path) -> None:
    methods = {name: evaluate_match(m, GT) for name, m in MATCHES.items()}
    methods["nearest_neighbour"] = {**methods["nearest_neighbour"].to_dict(), "time_s": 1.5}
    path = write_metrics_json(tmp_path / "metrics.json", DATASET, methods, extra={"seed": 3})
    doc = json.loads(path.read_text())
    assert list(doc) == ["dataset", "methods", "seed"]
    assert doc["dataset"] == DATASET
    assert list(doc["methods"]) == ["multi_scale", "single_scale", "nearest_neighbour"]
    ms = doc["methods"]["multi_scale"]
    assert ms["recall_at_100p"] == 1.0 and ms["auc"] == 1.0 and ms["ap"] == 1.0
    assert ms["recall_at_1"] == 1.0 and ms["n_queries"] == 4 and ms["n_with_ground_truth"] == 4
    assert doc["methods"]["single_scale"]["recall_at_100p"] == pytest.approx(0.25)
    assert doc["methods"]["nearest_neighbour"]["time_s"] == 1.5
    assert doc["methods"]["nearest_neighbour"]["threshold_at_100p"] is None  # null, not NaN
    assert _leftovers(tmp_path) == []
    assert os.stat(path).st_mode & 0o777 == 0o644


def test_metrics_json_non_finite_becomes_null(tmp_path) -> None:
    entry = {"recall_at_100p": 0.5, "auc": float("nan"), "ap": torch.tensor(0.25),
             "recall_at_1": 0.5, "n_queries": 4, "n_with_ground_truth": 4}
    doc = json.loads(write_metrics_json(tmp_path / "m.json", DATASET, {"x": entry}).read_text())
    assert doc["methods"]["x"]["auc"] is None and doc["methods"]["x"]["ap"] == 0.25


def test_metrics_json_validation(tmp_path) -> None:
    good = evaluate_match(MATCHES["multi_scale"], GT)
    with pytest.raises(ValueError, match=r"missing \['tolerance'\]"):
        write_metrics_json(tmp_path / "m.json", {k: v for k, v in DATASET.items()
                                                 if k != "tolerance"}, {"a": good})
    broken = {k: v for k, v in good.to_dict().items() if k != "ap"}
    with pytest.raises(ValueError, match=r"methods\['b'\] is missing \['ap'\]"):
        write_metrics_json(tmp_path / "m.json", DATASET, {"a": good, "b": broken})
    with pytest.raises(ValueError, match="non-empty"):
        write_metrics_json(tmp_path / "m.json", DATASET, {})
    with pytest.raises(ValueError, match="override"):
        write_metrics_json(tmp_path / "m.json", DATASET, {"a": good}, extra={"methods": 1})
    assert list(tmp_path.iterdir()) == []  # nothing written on a validation error


def test_pr_curves_csv(tmp_path) -> None:
    curves = {name: pr_curve(m, GT) for name, m in MATCHES.items()}
    path = write_pr_curves_csv(tmp_path / "pr.csv", curves)
    rows = list(csv.DictReader(path.open()))
    assert list(rows[0]) == ["method", "threshold", "precision", "recall"]
    assert len(rows) == sum(len(c) for c in curves.values())
    ss = [r for r in rows if r["method"] == "single_scale"]
    assert [float(r["threshold"]) for r in ss] == pytest.approx([-math.inf, 0.1, 0.2, 0.4])
    assert [float(r["precision"]) for r in ss] == pytest.approx([1, 1, 0.5, 2 / 3])
    assert [float(r["recall"]) for r in ss] == pytest.approx([0, 0.25, 0.25, 0.5])


def test_matches_csv(tmp_path) -> None:
    path = write_matches_csv(tmp_path / "matches.csv", MATCHES, GT)
    rows = list(csv.DictReader(path.open()))
    assert list(rows[0]) == ["method", "query", "reference", "cost", "correct", "speed"]
    assert {r["speed"] for r in rows} == {""}  # no method here carries a speed
    ss = [r for r in rows if r["method"] == "single_scale"]
    assert [int(r["query"]) for r in ss] == [0, 1, 2, 3]
    assert [int(r["reference"]) for r in ss] == [0, 2, -1, 3]
    assert [int(r["correct"]) for r in ss] == [1, 0, 0, 1]
    assert float(ss[2]["cost"]) == math.inf
    assert float(ss[1]["cost"]) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="Q=5"):
        write_matches_csv(tmp_path / "bad.csv", MATCHES, torch.eye(5, dtype=torch.bool))
    assert not (tmp_path / "bad.csv").exists()


def test_matches_csv_speed(tmp_path) -> None:
    speed = torch.tensor([1.0, 4 / 3, float("nan"), 0.75], dtype=torch.float64)
    m = Match(torch.tensor([0, 1, -1, 3]), torch.tensor([0.1, 0.2, math.inf, 0.4]), speed=speed)
    rows = list(csv.DictReader(write_matches_csv(tmp_path / "m.csv", {"ms": m}, GT).open()))
    assert [r["speed"] for r in rows] == ["1.0", "1.3333", "", "0.75"]


def test_format_table() -> None:
    methods = {name: evaluate_match(m, GT) for name, m in MATCHES.items()}
    text = format_table(methods)
    lines = text.splitlines()
    assert lines[0].split() == ["method", "R@100P", "AUC", "AP", "R@1"]
    assert len(lines) == 2 + 3 and len({len(line) for line in lines}) == 1  # aligned
    assert lines[2].split() == ["multi_scale", "1.000", "1.000", "1.000", "1.000"]
    assert lines[3].split()[:2] == ["single_scale", "0.250"]
    md = format_table(methods, markdown=True).splitlines()
    assert md[0].startswith("| method") and md[1].startswith("| :-")
    assert md[2].replace(" ", "") == "|multi_scale|1.000|1.000|1.000|1.000|"


def test_format_table_adds_recall_at_5_when_present() -> None:
    ranked = torch.tensor([[0, 1, 2, 3, -1]] * 4)
    m = Match(torch.tensor([0, 1, 2, 3]), torch.tensor([0.1, 0.2, 0.3, 0.4]), ranked)
    lines = format_table({"a": evaluate_match(m, GT), "b": {"recall_at_100p": 0.5}}).splitlines()
    assert lines[0].split()[-1] == "R@5"
    assert lines[2].split()[-1] == "1.000"
    assert lines[3].split() == ["b", "0.500", "-", "-", "-", "-"]


def test_atomic_open_keeps_old_file_when_writer_raises(tmp_path) -> None:
    path = tmp_path / "metrics.json"
    path.write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_open(path, "w") as f:
            f.write("half a fi")
            f.flush()
            raise RuntimeError("boom")
    assert path.read_text() == "old"
    assert _leftovers(tmp_path) == []


def test_atomic_open_replaces_and_keeps_mode(tmp_path) -> None:
    path = tmp_path / "sub" / "a.csv"
    with atomic_open(path, "w") as f:
        f.write("x\n")
    os.chmod(path, 0o664)
    with atomic_open(path, "wb") as f:
        f.write(b"y\n")
    assert path.read_bytes() == b"y\n" and os.stat(path).st_mode & 0o777 == 0o664
    assert _leftovers(path.parent) == []
    with pytest.raises(ValueError, match="mode"):
        with atomic_open(path, "a"):
            pass
