"""Training under several conditions: views of the reference, shrinkage toward Euclidean, no learning."""

from __future__ import annotations

import json

import pytest
import torch

from mspr_torch.heads import HeadBank, LMNNLoss, shrink_toward_euclidean
from mspr_torch.scales import Scale, build_tilings
from mspr_torch.training import (
    HeadTrainer,
    HeadTraining,
    knn_accuracy,
    load_head_checkpoint,
    split_reference,
    train_heads,
)

QUIET = {"enable_progress_bar": False, "enable_model_summary": False, "accelerator": "cpu"}


def walk(n=120, p=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.cumsum(0.3 * torch.randn(n, p, generator=g), 0) + 0.3 * torch.randn(n, p, generator=g)


def views_of(x, n_views=2, seed=1):
    """The same places under other conditions: a gain, an offset and noise per view."""
    g = torch.Generator().manual_seed(seed)
    return torch.stack([1.3 * x + 0.5 + 0.2 * torch.randn(x.shape, generator=g) for _ in range(n_views)])


def test_shrinkage_moves_heads_linearly_back_to_a_scaled_identity():
    g = torch.Generator().manual_seed(0)
    L = torch.randn(3, 4, 4, generator=g, dtype=torch.float64)
    scale = L.flatten(1).norm(dim=1) / 2  # ||L||_F / sqrt(E)
    eye = torch.eye(4, dtype=torch.float64)
    assert torch.equal(shrink_toward_euclidean(L, 1.0), L)
    assert torch.allclose(shrink_toward_euclidean(L, 0.0), scale[:, None, None] * eye)
    half = shrink_toward_euclidean(L, torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64))
    assert torch.allclose(half[1], 0.5 * scale[1] * eye + 0.5 * L[1]) and torch.equal(half[2], L[2])
    low_rank = torch.randn(2, 4, generator=g)  # E < P: the identity's first E rows
    assert torch.allclose(shrink_toward_euclidean(low_rank, 0.0),
                          low_rank.norm() / 2**0.5 * torch.eye(2, 4))
    with pytest.raises(ValueError, match=r"alpha must be in \[0, 1\]"):
        shrink_toward_euclidean(L, 1.5)


def test_views_layout_targets_impostors_and_validation():
    x = walk()
    views = views_of(x)
    tilings = build_tilings([Scale(6, 2), Scale(12, 1)], n_frames=x.shape[0])
    bank = HeadBank([Scale(6, 2), Scale(12, 1)], x.shape[1])
    loss = LMNNLoss(search="nearest", max_candidates=8)
    module = HeadTrainer(bank, loss, x, tilings, views=views, shrinkage=[0.0, 0.5, 1.0], anchor_views="other")
    tr, va = split_reference(x.shape[0], 5)
    n = tr.numel()
    assert torch.equal(module.train_x[:n], x[tr]) and torch.equal(module.train_x[n:2 * n], views[0, tr])
    # held-out queries are the views of the held-out frames, never the frames themselves
    assert torch.equal(module.val_x, torch.cat([views[0, va], views[1, va]]))
    assert module.n_anchors == 2 * n and (module.anchor_index >= n).all()
    module.on_fit_start()
    targets = module.targets[module.targets >= 0]
    assert (targets < n).all()  # targets are original reference frames
    # a view's frame has its own original among its targets when that is in its field
    assert (module.targets[:, n:] == tr.new_tensor(range(n)).repeat(2)[None, :, None]).any(-1).float().mean() > 0.5
    module.on_train_epoch_start()
    cand = module.candidates[module.candidates >= 0]
    assert cand.numel() and (cand < n).all()  # impostors are original reference frames
    acc = module.heldout_accuracy(choose_shrinkage=True)
    assert acc.shape == (3,) and set(module.shrink_alpha.tolist()) <= {0.0, 0.5, 1.0}
    # at the Euclidean start every alpha gives the same metric up to scale: ties keep alpha 0
    assert torch.equal(module.shrink_alpha, torch.zeros(3))


@pytest.mark.parametrize("shrinkage_by", ["head", "scale"])
def test_shrinkage_rules_pick_the_best_or_the_smallest_within_one_standard_error(monkeypatch, shrinkage_by):
    x = walk()
    tilings = build_tilings([Scale(6, 2), Scale(12, 1)], n_frames=x.shape[0])
    grid = [0.0, 0.25, 0.5, 1.0]
    # held-out accuracy per alpha (rows) and head (columns), as _accuracy_at would give it
    table = torch.tensor([[0.50, 0.60, 0.700],
                          [0.56, 0.60, 0.710],
                          [0.58, 0.55, 0.700],
                          [0.60, 0.61, 0.702]])
    picked = {}
    for rule in ("best", "one_se"):
        module = HeadTrainer(HeadBank([Scale(6, 2), Scale(12, 1)], x.shape[1]), LMNNLoss(search="nearest"),
                             x, tilings, views=views_of(x), shrinkage=grid, shrinkage_by=shrinkage_by,
                             shrinkage_rule=rule)
        monkeypatch.setattr(module, "_accuracy_at", lambda alpha, *a: table[grid.index(alpha)])
        acc = module.heldout_accuracy(choose_shrinkage=True)
        picked[rule] = module.shrink_alpha.tolist()
        assert module.single_frame_rule == "one_se"  # the default, whatever the sequences' rule
        picked["single_frame"] = module.single_frame_alpha.tolist()
        # the accuracy returned is each head's own at its chosen alpha
        assert torch.equal(acc, table[[grid.index(a) for a in picked[rule]], torch.arange(3)])
    n = module.val_labels.shape[1]  # held-out queries per head
    if shrinkage_by == "head":
        assert picked["best"] == [1.0, 1.0, 0.25]  # each head's best
        se = [(b * (1 - b) / n) ** 0.5 for b in (0.60, 0.61, 0.71)]
        # the plain rule: the first alpha of the grid whose accuracy reaches best - se
        want = [next(a for i, a in enumerate(grid) if table[i, h] >= best - s)
                for h, (best, s) in enumerate(zip((0.60, 0.61, 0.71), se))]
        assert picked["one_se"] == want and want[1] == 0.0 and want[2] == 0.0
    else:  # the two offsets of scale 6 share one alpha on their mean accuracy
        assert picked["best"][0] == picked["best"][1] == 1.0 and picked["best"][2] == 0.25
        mean = (table[:, 0] + table[:, 1]) / 2
        best = float(mean.max())
        s = (best * (1 - best) / (2 * n)) ** 0.5
        want = next(a for i, a in enumerate(grid) if mean[i] >= best - s)
        assert picked["one_se"][:2] == [want, want]
    assert picked["single_frame"] == picked["one_se"]
    with pytest.raises(ValueError, match="single_frame_rule"):
        HeadTraining(single_frame_rule="median")
    with pytest.raises(ValueError, match="shrinkage_rule"):
        HeadTrainer(HeadBank([Scale(6, 2), Scale(12, 1)], x.shape[1]), LMNNLoss(), x, tilings,
                    shrinkage=grid, shrinkage_rule="median")


def test_views_need_the_nearest_search_and_the_reference_shape():
    x = walk()
    tilings = build_tilings([Scale(6, 1)], n_frames=x.shape[0])
    bank = HeadBank([Scale(6, 1)], x.shape[1])
    with pytest.raises(ValueError, match="search='nearest'"):
        HeadTrainer(bank, LMNNLoss(), x, tilings, views=views_of(x))
    with pytest.raises(ValueError, match="views must be"):
        HeadTrainer(bank, LMNNLoss(search="nearest"), x, tilings, views=views_of(x)[:, :-1])


def test_training_with_views_learns_the_condition_change_and_checkpoints_the_shrinkage(tmp_path):
    x = walk(n=200, p=6)
    views = views_of(x, n_views=2, seed=1)
    unseen = views_of(x, n_views=1, seed=9)[0]  # the same kind of change, never trained on
    scales = [Scale(6, 2), Scale(12, 2)]
    tilings = build_tilings(scales, n_frames=x.shape[0])
    labels = torch.stack([t.labels for t in tilings])
    settings = HeadTraining(loss=LMNNLoss(search="nearest", max_candidates=16), batch_size=None,
                            shrinkage=(0.0, 0.5, 1.0), patience=20)
    bank = train_heads(x, tilings, settings, output_dir=tmp_path, views=views,
                       trainer={**QUIET, "max_epochs": 25})
    ckpt = load_head_checkpoint(json.loads((tmp_path / "heads_done.json").read_text())["best"])
    assert ckpt.shrinkage is not None and ckpt.shrinkage.shape == (4,)
    assert torch.allclose(bank.L, ckpt.bank.L)  # the returned heads are the shrunk ones
    # single-frame matching's heads: the raw heads shrunk by their own (one-SE) choice
    state = torch.load(json.loads((tmp_path / "heads_done.json").read_text())["best"], weights_only=True)["state_dict"]
    single = state["single_frame_alpha"]
    assert (single <= state["shrink_alpha"]).all()  # never less shrunk than the sequence heads
    assert bool((single != 1).any())  # measured here: [1, 1, 1, 0.5] against [1, 1, 1, 1]
    assert torch.allclose(bank.single_frame_L, shrink_toward_euclidean(state["bank.L"], single))
    assert torch.allclose(bank.embed_head_single_frame(x, bank.keys[3]), x @ bank.single_frame_L[3].T)
    # a checkpoint written before single-frame shrinkage: single frames use the sequence heads
    del state["single_frame_alpha"]
    old = torch.load(json.loads((tmp_path / "heads_done.json").read_text())["best"], weights_only=True)
    old["state_dict"] = state
    torch.save(old, tmp_path / "before.ckpt")
    before = load_head_checkpoint(tmp_path / "before.ckpt").bank
    assert before.single_frame_L is None and torch.equal(before.embed_head_single_frame(x, "s6_o1"),
                                                          before.embed_head(x, "s6_o1"))

    def cross_condition_accuracy(b):
        with torch.no_grad():
            return knn_accuracy(b.embed(unseen), b.embed(x), labels, labels, k=2).mean().item()

    # The views differ from the reference by a gain, an offset (nothing centres them here)
    # and noise; the unseen view's frames must find their own field better than under the
    # Euclidean metric. Measured: 2-NN field accuracy 0.576 -> 0.775 (CPU, this setup).
    assert cross_condition_accuracy(bank) >= cross_condition_accuracy(HeadBank(scales, 6)) + 0.1


def test_no_learning_writes_identity_heads_that_reload(tmp_path):
    x = walk()
    tilings = build_tilings([Scale(6, 2)], n_frames=x.shape[0])
    bank = train_heads(x, tilings, HeadTraining(learn=False), output_dir=tmp_path, views=views_of(x),
                       trainer=QUIET)
    assert torch.equal(bank.L, torch.eye(6).expand(2, 6, 6))
    again = train_heads(x, tilings, HeadTraining(learn=False), output_dir=tmp_path, views=views_of(x),
                        trainer=QUIET)  # finished: reloaded, not rewritten
    assert torch.equal(again.L, bank.L)


def test_step_with_views_equals_the_loss_on_every_frame():
    # the step embeds only the original frames and the batch's anchors; value and gradient
    # must be those of the loss on all training frames
    x = walk()
    tilings = build_tilings([Scale(6, 2), Scale(12, 1)], n_frames=x.shape[0])
    bank = HeadBank([Scale(6, 2), Scale(12, 1)], x.shape[1])
    with torch.no_grad():
        bank.L.add_(0.1 * torch.randn(bank.L.shape, generator=torch.Generator().manual_seed(2)))
    module = HeadTrainer(bank, LMNNLoss(search="nearest", max_candidates=8), x, tilings, views=views_of(x))
    module.log = lambda *a, **k: None
    module.on_fit_start()
    module.on_train_epoch_start()
    batch = torch.tensor([0, 5, 97, 150, 200, 201])  # positions among the anchors: every view
    got = module.training_step(batch, 0)
    (g_got,) = torch.autograd.grad(got, bank.L)
    want = module.loss(bank.embed(module.train_x), module.train_labels, module.targets,
                       anchors=module.anchor_index[batch], candidates=module.candidates)
    (g_want,) = torch.autograd.grad(want, bank.L)
    assert torch.allclose(got, want, rtol=1e-5) and torch.allclose(g_got, g_want, rtol=1e-4, atol=1e-6)


def test_the_euclidean_accuracy_computed_once_stays_that_of_shrinkage_zero():
    """Validation keeps shrinkage 0's accuracy from its first computation; after the heads
    move it must still be what the Euclidean metric gives, and every other alpha fresh."""
    x = walk()
    tilings = build_tilings([Scale(6, 2), Scale(12, 1)], n_frames=x.shape[0])
    bank = HeadBank([Scale(6, 2), Scale(12, 1)], x.shape[1])
    module = HeadTrainer(bank, LMNNLoss(search="nearest", max_candidates=8), x, tilings,
                         views=views_of(x), shrinkage=[0.0, 1.0])
    module.on_fit_start()
    module.heldout_accuracy(choose_shrinkage=True)
    with torch.no_grad():
        bank.L.copy_(torch.randn(bank.L.shape, generator=torch.Generator().manual_seed(5)))
    db = module.database
    eye = torch.eye(x.shape[1])[None].expand(3, -1, -1)
    want = knn_accuracy(module.val_x @ eye, module.train_x[db] @ eye, module.val_labels, module.train_labels[:, db])
    learned = knn_accuracy(bank.embed(module.val_x), bank.embed(module.train_x[db]),
                           module.val_labels, module.train_labels[:, db])
    assert not torch.equal(learned, want)  # the moved heads rank otherwise
    acc = module.heldout_accuracy(choose_shrinkage=True)
    best = torch.maximum(want, learned)
    assert torch.equal(acc, best)
    assert torch.equal(module.shrink_alpha, (learned > want).float())
