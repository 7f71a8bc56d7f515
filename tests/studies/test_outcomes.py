"""Per-query outcomes: read back from matches.csv, and their point metrics."""

from __future__ import annotations

import math

import pytest
import torch

from mspr_torch.eval.export import write_matches_csv
from mspr_torch.eval.metrics import evaluate_match
from mspr_torch.match import Match
from mspr_torch.studies import outcomes_from_match, point_metrics, read_matches_csv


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
