"""Parameter studies: bootstrap intervals, paired tests, aggregation, and the study driver."""

from __future__ import annotations

import csv
import importlib.util
import math

import numpy as np
import pytest
import torch

from mspr_torch.eval.export import write_matches_csv
from mspr_torch.eval.metrics import evaluate_match
from mspr_torch.match import Match
from mspr_torch.paths import PROJECT_ROOT
from mspr_torch.studies import (
    STUDY_COLUMNS,
    QueryOutcomes,
    aggregate_study,
    bootstrap_indices,
    format_study_markdown,
    infeasible_reason,
    mcnemar_test,
    outcomes_from_match,
    paired_bootstrap_test,
    percentile_interval,
    point_metrics,
    read_matches_csv,
    resample_metrics,
    study_settings,
    write_study_csv,
)


def synthetic_outcomes(n: int, p_correct: float, separation: float, seed: int) -> QueryOutcomes:
    """Per-query outcomes: correct frames cost U(0, 1), wrong ones U(1 - sep, 2 - sep)."""
    gen = torch.Generator().manual_seed(seed)
    correct = torch.rand(n, generator=gen) < p_correct
    cost = torch.rand(n, generator=gen, dtype=torch.float64)
    cost = torch.where(correct, cost, cost + 1 - separation)
    return QueryOutcomes(cost, correct, torch.ones(n, dtype=torch.bool))


def worse_copy(o: QueryOutcomes, flip: float, seed: int) -> QueryOutcomes:
    """The same frames with a fraction ``flip`` of the correct ones made wrong and confident."""
    gen = torch.Generator().manual_seed(seed)
    lose = o.correct & (torch.rand(o.n_queries, generator=gen) < flip)
    cost = torch.where(
        lose, torch.rand(o.n_queries, generator=gen, dtype=torch.float64) * 0.5, o.cost
    )
    return QueryOutcomes(cost, o.correct & ~lose, o.has_ground_truth)


def test_point_metrics_match_evaluate_match_through_matches_csv(tmp_path):
    gen = torch.Generator().manual_seed(0)
    q, r = 40, 50
    gt = torch.zeros(q, r, dtype=torch.bool)
    gt[torch.arange(q), torch.arange(q)] = True
    gt[5] = False  # a frame without ground truth
    index = torch.randint(0, r, (q,), generator=gen)
    index[::3] = torch.arange(q)[::3]
    index[7] = -1
    cost = torch.rand(q, generator=gen, dtype=torch.float64)
    cost[7] = math.inf
    match = Match(index, cost)
    write_matches_csv(tmp_path / "matches.csv", {"m": match}, gt)
    read = read_matches_csv(tmp_path / "matches.csv", gt.any(dim=1), ["m"])["m"]
    ref = evaluate_match(match, gt)
    for o in (read, outcomes_from_match(match, gt)):
        pm = point_metrics(o)
        assert pm.r100p == pytest.approx(ref.recall_at_100p, abs=1e-12)
        assert pm.auc == pytest.approx(ref.auc, abs=1e-12)
        assert pm.r1 == pytest.approx(ref.recall_at_1, abs=1e-12)
    with pytest.raises(ValueError, match="no rows for methods"):
        read_matches_csv(tmp_path / "matches.csv", gt.any(dim=1), ["other"])
    with pytest.raises(ValueError, match="one row per query frame"):
        read_matches_csv(tmp_path / "matches.csv", torch.ones(q + 1, dtype=torch.bool))


def test_bootstrap_interval_contains_the_estimate_and_shrinks_with_more_queries():
    widths = {}
    for n in (100, 1600):
        o = synthetic_outcomes(n, p_correct=0.7, separation=0.5, seed=n)
        ms = resample_metrics([o], bootstrap_indices(n, 300, seed=1))
        assert ms.r100p == pytest.approx(point_metrics(o).r100p)
        r100 = percentile_interval(ms.r100p, ms.r100p_samples)
        area = percentile_interval(ms.auc, ms.auc_samples)
        assert r100.lo <= r100.value <= r100.hi
        assert area.lo <= area.value <= area.hi
        assert 0.1 < r100.value < 0.6  # the data are not degenerate (R@100P neither 0 nor 1)
        widths[n] = (r100.hi - r100.lo, area.hi - area.lo)
    # 16x the queries: about a quarter of the width; require at least a halving
    assert widths[1600][0] < 0.5 * widths[100][0]
    assert widths[1600][1] < 0.5 * widths[100][1]


def test_paired_test_p_values_by_hand():
    t = paired_bootstrap_test(1.0, np.array([1.0, 2.0, 3.0, 4.0]), np.array([2.0, 2.0, 2.0, 2.0]))
    # d = [-1, 0, 1, 2]: P(d <= 0) = 0.5, P(d >= 0) = 0.75
    assert (t.diff, t.p_one_sided, t.p_two_sided) == (1.0, 0.5, 1.0)
    t = paired_bootstrap_test(1.0, np.array([3.0, 3.0, 3.0, 1.0]), np.array([2.0, 2.0, 2.0, 2.0]))
    assert (t.p_one_sided, t.p_two_sided) == (0.25, 0.5)


def test_paired_test_detects_a_clearly_better_method_and_not_identical_ones():
    n = 300
    good = synthetic_outcomes(n, p_correct=0.8, separation=0.3, seed=3)
    bad = worse_copy(good, flip=0.4, seed=4)
    idx = bootstrap_indices(n, 500, seed=0)
    a, b = resample_metrics([good], idx), resample_metrics([bad], idx)
    for metric in ("r100p", "auc"):
        diff = getattr(a, metric) - getattr(b, metric)
        assert diff > 0
        t = paired_bootstrap_test(
            diff, getattr(a, f"{metric}_samples"), getattr(b, f"{metric}_samples")
        )
        assert t.p_one_sided < 0.01 and t.p_two_sided < 0.02, metric
        rev = paired_bootstrap_test(
            -diff, getattr(b, f"{metric}_samples"), getattr(a, f"{metric}_samples")
        )
        assert rev.p_one_sided > 0.99, metric
        same = paired_bootstrap_test(
            0.0, getattr(a, f"{metric}_samples"), getattr(a, f"{metric}_samples")
        )
        assert same.p_one_sided == 1.0 and same.p_two_sided == 1.0


def test_mcnemar_exact_binomial():
    a = torch.tensor([True] * 10 + [False] * 5)
    b = torch.tensor([True] * 2 + [False] * 8 + [False] * 5)
    t = mcnemar_test(a, b)
    assert (t.only_a, t.only_b) == (8, 0)
    assert t.p_value == pytest.approx(2 * 0.5**8)
    assert mcnemar_test(a, a).p_value == 1.0
    b2 = torch.tensor([True] * 9 + [False] * 5 + [True])
    assert mcnemar_test(a, b2).p_value == pytest.approx(1.0)  # one each way


def test_settings_follow_the_paper_grid_and_infeasible_ones_are_named():
    st = study_settings([1, 6], [1, 5])
    assert [s.sizes for s in st] == [(6,), (6,), (6, 7, 8, 10, 12, 14), (6, 14, 34, 81, 192, 457)]
    assert st[1].ratio == pytest.approx(2**1.25)
    assert infeasible_reason(st[2], 200) is None
    assert infeasible_reason(st[3], 200) == "n/a (longest scale 457 > route length 200 frames)"
    with pytest.raises(ValueError, match="ratio exponents"):
        study_settings([1], [0])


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


def _driver():
    spec = importlib.util.spec_from_file_location(
        "param_study", PROJECT_ROOT / "benchmarks" / "param_study.py"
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

    monkeypatch.setattr(driver.run, "train", no_training)
    again = driver.main(argv + ["--no-plots"])
    with open(again / "study.csv", newline="") as f:
        assert list(csv.DictReader(f)) == table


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
