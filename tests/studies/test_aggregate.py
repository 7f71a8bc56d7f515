"""Aggregation of a study's runs into rows, and the rows as study.csv and study.md."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from mspr_torch.studies import (
    STUDY_COLUMNS,
    aggregate_study,
    format_study_markdown,
    infeasible_reason,
    point_metrics,
    study_settings,
    write_study_csv,
)
from tests.studies.fake_outcomes import synthetic_outcomes


def test_aggregation_skips_infeasible_settings_and_tests_against_the_baseline(tmp_path):
    n = 120
    settings = study_settings([1, 2, 6], [4, 5])  # (6,), (6,12), (6,14), (6..192), (6..457)
    single = synthetic_outcomes(n, 0.6, 0.5, seed=10)
    better = synthetic_outcomes(n, 0.9, 0.1, seed=11)
    results = {
        (6,): {0: {"multi_scale": single, "single_scale": single}},
        (6, 12): {0: {"multi_scale": better, "single_scale": single}},
        (6, 14): {0: {"multi_scale": single, "single_scale": single}},
    }
    for s in settings:
        if s.sizes not in results:
            results[s.sizes] = infeasible_reason(s, 150)
    rows = aggregate_study(
        settings,
        results,
        methods=["multi_scale", "single_scale"],
        baseline_sizes=(6,),
        n_resamples=200,
    )
    assert len(rows) == len(settings) * 2
    by = {(r.count, r.ratio_k, r.method): r for r in rows}
    skipped = [r for r in rows if r.count == 6]
    assert len(skipped) == 4 and not any(r.ok for r in skipped)
    assert by[6, 4, "multi_scale"].status == "n/a (longest scale 192 > route length 150 frames)"
    assert math.isnan(by[6, 5, "multi_scale"].r100p)
    base = by[1, 4, "single_scale"]
    assert base.ok and math.isnan(base.p_auc)  # the baseline is not tested against itself
    assert by[1, 5, "single_scale"].auc == base.auc  # count 1 is one run for every ratio
    assert by[2, 4, "multi_scale"].p_auc < 0.01 and by[2, 4, "multi_scale"].p_r100p < 0.05
    assert by[2, 5, "multi_scale"].p_auc == 1.0  # identical outcomes: not significant
    assert by[2, 4, "multi_scale"].n_queries == n and by[2, 4, "multi_scale"].n_seeds == 1

    write_study_csv(tmp_path / "study.csv", rows)
    with open(tmp_path / "study.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert tuple(table[0]) == STUDY_COLUMNS
    assert len(table) == len(rows)
    na = [t for t in table if t["count"] == "6"]
    assert all(t["r100p"] == "" and t["status"].startswith("n/a (longest scale") for t in na)
    assert {t["sizes"] for t in table if t["count"] == "2"} == {"6;12", "6;14"}
    md = format_study_markdown(rows, title="t", baseline="single_scale [6]", n_resamples=200)
    assert "n/a (longest scale 457 > route length 150 frames)" in md
    grid_rows = [ln for ln in md.splitlines() if ln.startswith("| 2 | ") and "(6,12)" in ln]
    assert len(grid_rows) == 2 and all("(6,14)" in ln for ln in grid_rows)  # R@100P, AUC grids


def test_several_seeds_average_and_report_their_spread():
    n = 80
    a0, a1 = synthetic_outcomes(n, 0.7, 0.5, seed=20), synthetic_outcomes(n, 0.5, 0.5, seed=21)
    settings = study_settings([1, 2], [4])
    results = {
        (6,): {0: {"single_scale": a1}, 1: {"single_scale": a1}},
        (6, 12): {0: {"single_scale": a0}, 1: {"single_scale": a1}},
    }
    rows = aggregate_study(
        settings, results, methods=["single_scale"], baseline_sizes=(6,), n_resamples=100
    )
    two = rows[1]
    assert two.n_seeds == 2
    assert two.auc == pytest.approx((point_metrics(a0).auc + point_metrics(a1).auc) / 2)
    assert two.auc_sd_seeds == pytest.approx(
        np.std([point_metrics(a0).auc, point_metrics(a1).auc], ddof=1)
    )
    assert math.isnan(two.p_mcnemar_r1)  # McNemar is reported for single-seed studies only
    results[(6,)] = {0: {"single_scale": a1}}
    with pytest.raises(ValueError, match="same seeds"):
        aggregate_study(
            settings, results, methods=["single_scale"], baseline_sizes=(6,), n_resamples=10
        )
