"""RefreshSchedule: when impostor candidates are searched again, and a resumed run keeps it."""

from __future__ import annotations

import csv

import pytest
import torch

from mspr_torch.heads import ImpostorCandidates, LMNNLoss
from mspr_torch.scales import Scale, build_tilings
from mspr_torch.training import HeadTraining, RefreshSchedule, load_head_checkpoint, train_heads

QUIET = {"enable_progress_bar": False, "enable_model_summary": False, "accelerator": "cpu"}


def found(n_active, n_missed_previous):
    """A search result with these counts (the schedule reads nothing else)."""
    return ImpostorCandidates(index=torch.zeros(1, 1, dtype=torch.long), n_active=n_active,
                              n_missed=0, n_missed_previous=n_missed_previous, n_overflow=0)


def test_arguments_are_checked():
    with pytest.raises(ValueError, match="every must be >= 1"):
        RefreshSchedule(every=0)
    with pytest.raises(ValueError, match="tolerance must be in"):
        RefreshSchedule(tolerance=2.0)
    with pytest.raises(ValueError, match="max_every must be >= every=4"):
        RefreshSchedule(every=4, tolerance=1e-3, max_every=2)
    assert RefreshSchedule(every=10).every == 10  # a fixed interval has no upper bound


def test_due_after_interval_epochs_and_first_epoch():
    s = RefreshSchedule()
    assert s.is_due(0, -1, 1) and s.is_due(7, -1, 4)  # nothing searched yet
    assert [e for e in range(10) if s.is_due(e, 3, 4)] == [7, 8, 9]
    assert not s.is_due(3, 3, 1) and s.is_due(4, 3, 1)


def test_interval_adapts_to_the_measured_staleness():
    fixed = RefreshSchedule(every=3)
    assert fixed.next_interval(3, found(100, 50)) == 3  # no tolerance: never adapts
    s = RefreshSchedule(every=2, tolerance=0.01, max_every=8)
    assert s.next_interval(2, found(100, None)) == 2  # first search: nothing to measure
    assert s.next_interval(2, found(100, 1)) == 4  # 1 % missed <= tolerance: doubles
    assert s.next_interval(8, found(100, 0)) == 8  # capped at max_every
    assert s.next_interval(4, found(100, 2)) == 2  # 2 % > tolerance: halves
    assert s.next_interval(1, found(100, 90)) == 1  # never below one epoch
    assert s.next_interval(2, found(0, 0)) == 4  # no active term: nothing missed


def _searches(out):
    """(epoch, interval) of each search logged by the latest run in ``out``."""
    latest = max((out / "logs").iterdir(), key=lambda d: int(d.name.split("_")[1]))
    with open(latest / "metrics.csv") as f:
        return [(int(r["epoch"]), float(r["train/refresh_every"])) for r in csv.DictReader(f)
                if r.get("train/refresh_every")]


def test_resumed_run_keeps_the_adapted_interval(tmp_path):
    g = torch.Generator().manual_seed(0)
    walk = torch.cumsum(0.3 * torch.randn(150, 8, generator=g), 0)
    x = walk + 0.5 * torch.randn(150, 8, generator=g)
    tilings = build_tilings([Scale(6, 2), Scale(12, 2)], n_frames=150)
    settings = HeadTraining(loss=LMNNLoss(max_candidates=64),
                            refresh=RefreshSchedule(every=1, tolerance=0.0), batch_size=40, patience=100)

    def run(out, epochs):
        train_heads(x, tilings, settings, output_dir=out, seed=2, trainer={**QUIET, "max_epochs": epochs})
        return _searches(out), load_head_checkpoint(out / "checkpoints" / "last.ckpt").bank.L

    first, _ = run(tmp_path / "a", 2)  # "killed" after 2 epochs ...
    later, resumed = run(tmp_path / "a", 7)  # ... and resumed
    straight, uninterrupted = run(tmp_path / "b", 7)
    assert straight[:3] == [(0, 1.0), (1, 2.0), (3, 4.0)]  # the interval did adapt
    assert first + later == straight  # the same searches, at the same epochs, with the same intervals
    torch.testing.assert_close(resumed, uninterrupted, rtol=1e-6, atol=1e-6)
