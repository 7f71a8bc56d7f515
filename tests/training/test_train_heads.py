"""train_heads: checkpoints, resume after a kill, fine-tuning start, reload checks."""

from __future__ import annotations

import functools
import json

import pytest
import torch

from mspr_torch.heads import HeadBank, LMNNLoss
from mspr_torch.scales import Scale, build_tilings
from mspr_torch.training import (
    HeadTrainer,
    HeadTraining,
    RefreshSchedule,
    knn_accuracy,
    load_head_bank,
    load_head_checkpoint,
    split_reference,
    train_heads,
)

QUIET = {"enable_progress_bar": False, "enable_model_summary": False, "accelerator": "cpu"}


def walk_features(n=150, p=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.cumsum(0.3 * torch.randn(n, p, generator=g), 0) + 0.5 * torch.randn(n, p, generator=g)


@pytest.fixture(scope="module")
def problem():
    x = walk_features()
    tilings = build_tilings([Scale(6, 2), Scale(12, 2)], n_frames=x.shape[0])
    return x, tilings


def test_split_reference():
    tr, va = split_reference(12, 5)
    assert va.tolist() == [4, 9]
    assert tr.tolist() == [0, 1, 2, 3, 5, 6, 7, 8, 10, 11]
    with pytest.raises(ValueError, match="val_every"):
        split_reference(12, 1)


def test_knn_accuracy_matches_loop():
    g = torch.Generator().manual_seed(0)
    q, r = torch.randn(2, 9, 3, generator=g), torch.randn(2, 20, 3, generator=g)
    ql, rl = torch.randint(0, 3, (2, 9), generator=g), torch.randint(0, 3, (2, 20), generator=g)
    acc = knn_accuracy(q, r, ql, rl, k=1, max_chunk_elements=30)
    for h in range(2):
        nn = torch.cdist(q[h], r[h]).argmin(1)
        assert acc[h].item() == pytest.approx((rl[h][nn] == ql[h]).float().mean().item())
    acc3 = knn_accuracy(q, r, ql, rl, k=3)
    for h in range(2):
        nn3 = torch.cdist(q[h], r[h]).topk(3, largest=False).indices
        votes = rl[h][nn3]
        pred = [max(range(3), key=lambda c: ((v == c).sum().item(), -(v == c).float().argmax().item()
                                             if (v == c).any() else -9)) for v in votes]
        assert acc3[h].item() == pytest.approx((torch.tensor(pred) == ql[h]).float().mean().item())


def test_resume_continues_and_matches_uninterrupted(problem, tmp_path):
    x, tilings = problem
    kw = dict(settings=HeadTraining(batch_size=40, patience=100), seed=3)
    # "killed" after 2 epochs, then resumed up to 4
    train_heads(x, tilings, output_dir=tmp_path / "a", trainer={**QUIET, "max_epochs": 2}, **kw)
    first = load_head_checkpoint(tmp_path / "a" / "checkpoints" / "last.ckpt")
    steps_per_epoch = -(-split_reference(len(x))[0].numel() // 40)  # 120 training frames -> 3
    assert (first.epoch, first.global_step) == (1, 2 * steps_per_epoch)
    train_heads(x, tilings, output_dir=tmp_path / "a", trainer={**QUIET, "max_epochs": 4}, **kw)
    resumed = load_head_checkpoint(tmp_path / "a" / "checkpoints" / "last.ckpt")
    assert (resumed.epoch, resumed.global_step) == (3, 4 * steps_per_epoch)  # continued, not restarted
    # seeded and deterministic: same heads as one uninterrupted 4-epoch run
    train_heads(x, tilings, output_dir=tmp_path / "b", trainer={**QUIET, "max_epochs": 4}, **kw)
    straight = load_head_checkpoint(tmp_path / "b" / "checkpoints" / "last.ckpt")
    torch.testing.assert_close(resumed.bank.L, straight.bank.L, rtol=1e-6, atol=1e-6)
    assert not torch.allclose(resumed.bank.L, first.bank.L)
    # finished run with the same inputs: reloaded, nothing retrained
    done = json.loads((tmp_path / "a" / "heads_done.json").read_text())
    mtime = (tmp_path / "a" / "checkpoints" / "last.ckpt").stat().st_mtime_ns
    bank = train_heads(x, tilings, output_dir=tmp_path / "a", trainer={**QUIET, "max_epochs": 4}, **kw)
    assert (tmp_path / "a" / "checkpoints" / "last.ckpt").stat().st_mtime_ns == mtime
    torch.testing.assert_close(bank.L, load_head_bank(done["best"]).L)
    # resuming with other inputs is refused
    with pytest.raises(ValueError, match="other inputs"):
        train_heads(x + 1.0, tilings, output_dir=tmp_path / "a",
                    trainer={**QUIET, "max_epochs": 5}, **kw)


def test_checkpoint_contents_and_feature_size_check(problem, tmp_path):
    x, tilings = problem
    train_heads(x, tilings, HeadTraining(out_dim=5), output_dir=tmp_path,
                trainer={**QUIET, "max_epochs": 1}, extra_state={"pca": {"dim": 8}})
    ckpt = load_head_checkpoint(tmp_path / "checkpoints" / "last.ckpt", expected_in_dim=8)
    assert ckpt.bank.keys == ["s6_o1", "s6_o2", "s12_o1", "s12_o2"]
    assert ckpt.bank.L.shape == (4, 5, 8)
    assert ckpt.extra_state == {"pca": {"dim": 8}}
    assert ckpt.hparams["loss"]["k_targets"] == 3
    assert ckpt.hparams["refresh"] == {"every": 1, "tolerance": None, "max_every": 8}
    for a, b in zip(ckpt.tilings, tilings):
        assert a.key == b.key and a.offset == b.offset and torch.equal(a.labels, b.labels)
    with pytest.raises(ValueError, match="8-d features.*but the current features are 16-d"):
        load_head_bank(tmp_path / "checkpoints" / "last.ckpt", expected_in_dim=16)


def test_init_state_is_the_start(problem, tmp_path):
    x, tilings = problem
    init = HeadBank([Scale(6, 2), Scale(12, 2)], in_dim=8)
    with torch.no_grad():
        init.L.mul_(0.5).add_(0.01)
    frozen = functools.partial(torch.optim.SGD, lr=0.0)  # no update: the result is the start
    bank = train_heads(x, tilings, HeadTraining(optimizer=frozen), output_dir=tmp_path,
                       trainer={**QUIET, "max_epochs": 1}, init_state=init)
    torch.testing.assert_close(bank.L, init.L)
    with pytest.raises(ValueError, match="feature size 8 vs 6"):
        train_heads(x[:, :6], tilings, output_dir=tmp_path / "c", init_state=init, trainer=QUIET)


def test_module_rejects_mismatched_tilings(problem):
    x, tilings = problem
    bank = HeadBank([Scale(6, 2)], in_dim=8)
    with pytest.raises(ValueError, match="do not match"):
        HeadTrainer(bank, LMNNLoss(), x, tilings)


def test_candidate_training_follows_the_dense_objective(problem, tmp_path):
    # Impostor candidates refreshed every epoch (slack 0.5) and the dense search every step
    # optimise the same loss here: same heads after 4 epochs, and no active term missed.
    x, tilings = problem
    kw = dict(seed=1, resume=False,
              trainer={**QUIET, "max_epochs": 4, "precision": "64-true"})  # float64: no rounding noise
    dense = HeadTraining(loss=LMNNLoss(max_candidates=None), batch_size=40, patience=100)
    cand = HeadTraining(loss=LMNNLoss(max_candidates=64, candidate_slack=0.5),
                        refresh=RefreshSchedule(every=1), batch_size=40, patience=100)
    dense = train_heads(x, tilings, dense, output_dir=tmp_path / "d", **kw)
    cand = train_heads(x, tilings, cand, output_dir=tmp_path / "c", **kw)
    assert not torch.allclose(dense.L, HeadBank([Scale(6, 2), Scale(12, 2)], in_dim=8).L)
    torch.testing.assert_close(cand.L, dense.L, rtol=1e-9, atol=1e-10)
    import csv

    rows = list(csv.DictReader(open(tmp_path / "c" / "logs" / "version_0" / "metrics.csv")))
    missed = [float(r["train/impostors_missed_previous"]) for r in rows if r.get("train/impostors_missed_previous")]
    assert len(missed) == 3 and max(missed) == 0.0  # searches at epochs 1..3 found nothing new
    assert all(float(r["train/impostors_missed"]) == 0.0 for r in rows if r.get("train/impostors_missed"))


def test_adaptive_refresh_interval_follows_the_dense_objective(problem, tmp_path):
    # With a refresh tolerance of 0 the interval doubles after every search whose replaced set
    # missed no active term; here no set goes stale, so the heads equal the dense ones.
    x, tilings = problem
    import csv

    kw = dict(seed=1, resume=False, trainer={**QUIET, "max_epochs": 6, "precision": "64-true"})
    dense = HeadTraining(loss=LMNNLoss(max_candidates=None), batch_size=40, patience=100)
    cand = HeadTraining(loss=LMNNLoss(max_candidates=64, candidate_slack=0.5),
                        refresh=RefreshSchedule(every=1, tolerance=0.0, max_every=4),
                        batch_size=40, patience=100)
    dense = train_heads(x, tilings, dense, output_dir=tmp_path / "d", **kw)
    cand = train_heads(x, tilings, cand, output_dir=tmp_path / "c", **kw)
    with open(tmp_path / "c" / "logs" / "version_0" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    searches = [(int(r["epoch"]), float(r["train/refresh_every"]), r.get("train/impostors_missed_previous"))
                for r in rows if r.get("train/refresh_every")]
    # searches at epochs 0, 1, 3 (intervals 1 -> 2 -> 4); none missed an active term
    assert [(e, i) for e, i, _ in searches] == [(0, 1.0), (1, 2.0), (3, 4.0)]
    assert all(float(m) == 0.0 for _, _, m in searches[1:])
    torch.testing.assert_close(cand.L, dense.L, rtol=1e-9, atol=1e-10)
