"""LMNN loss and its gradients against a plain triple loop, dense and on impostor candidates."""

from __future__ import annotations

import pytest
import torch

from mspr_torch.heads import HeadBank, LMNNLoss, select_impostor_candidates, select_target_neighbours
from mspr_torch.heads.lmnn_function import LMNNFunction
from mspr_torch.scales import Scale


def per_head(loss_fn, emb, labels, targets, anchors=None, candidates=None):
    """(H,) losses of (H, N, E) embeddings: what LMNNLoss averages over heads."""
    anchors = torch.arange(emb.shape[1]) if anchors is None else anchors
    return LMNNFunction.apply(emb, labels, targets, candidates, anchors, loss_fn.objective,
                              loss_fn.max_chunk_elements)


def loop_loss(emb, labels, targets, margin, mu, anchors=None):
    """(1 - mu) sum_ij d_ij + mu sum_ijl [margin + d_ij - d_il]_+, divided by #anchors."""
    n = emb.shape[0]
    anchors = range(n) if anchors is None else anchors.tolist()
    pull = emb.new_zeros(())
    push = emb.new_zeros(())
    for i in anchors:
        for j in targets[i].tolist():
            if j < 0:
                continue
            d_ij = ((emb[i] - emb[j]) ** 2).sum()
            pull = pull + d_ij
            for l in range(n):
                if labels[l] != labels[i]:
                    d_il = ((emb[i] - emb[l]) ** 2).sum()
                    push = push + torch.clamp(margin + d_ij - d_il, min=0)
    return ((1 - mu) * pull + mu * push) / len(anchors)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_loss_and_gradient_equal_loop(dtype):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(12, 5, generator=g, dtype=torch.float64)
    labels = torch.tensor([0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 3])
    targets = select_target_neighbours(x, labels, 3)
    L0 = torch.eye(5, dtype=torch.float64) + 0.3 * torch.randn(5, 5, generator=g, dtype=torch.float64)
    L_ref = L0.clone().requires_grad_(True)
    ref = loop_loss(x @ L_ref.T, labels, targets, margin=2.0, mu=0.3)
    ref.backward()

    L = L0.clone().to(dtype).requires_grad_(True)
    loss_fn = LMNNLoss(k_targets=3, margin=2.0, push_weight=0.3, max_chunk_elements=20)
    got = loss_fn(x.to(dtype) @ L.T, labels, targets)
    got.backward()
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    assert ref.item() > 0 and loss_fn.push_weight > 0
    assert got.item() == pytest.approx(ref.item(), rel=tol)
    assert L.grad is not None and L.grad.abs().sum() > 0
    torch.testing.assert_close(L.grad.double(), L_ref.grad, rtol=tol, atol=tol)


def test_zero_impostors_gives_pull_only():
    # Two far-apart tight clusters: no impostor within margin, loss = (1 - mu) * pull.
    x = torch.tensor([[0.0, 0.0], [0.1, 0.0], [0.0, 0.2], [10.0, 10.0], [10.1, 10.0], [10.0, 10.3]],
                     dtype=torch.float64)
    labels = torch.tensor([0, 0, 0, 1, 1, 1])
    loss_fn = LMNNLoss(k_targets=2, margin=1.0, push_weight=0.5)
    targets = select_target_neighbours(x, labels, 2)
    emb = x.clone().requires_grad_(True)
    got = loss_fn(emb, labels, targets)
    pull = sum(((x[i] - x[j]) ** 2).sum() for i in range(6) for j in targets[i].tolist())
    assert got.item() == pytest.approx(0.5 * pull.item() / 6, rel=1e-12)
    assert got.item() == pytest.approx(loop_loss(x, labels, targets, 1.0, 0.5).item(), rel=1e-12)
    got.backward()
    assert emb.grad.abs().sum() > 0
    # targets=None selects them from the embeddings themselves (same here)
    assert loss_fn(x, labels).item() == pytest.approx(got.item(), rel=1e-12)


def test_anchor_subset_equals_loop():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(10, 3, generator=g, dtype=torch.float64)
    labels = torch.arange(10) // 3
    targets = select_target_neighbours(x, labels, 2)
    anchors = torch.tensor([1, 4, 9, 7])
    emb = x.clone().requires_grad_(True)
    emb_ref = x.clone().requires_grad_(True)
    got = LMNNLoss(2, margin=1.5, max_chunk_elements=10)(emb, labels, targets, anchors=anchors)
    ref = loop_loss(emb_ref, labels, targets, 1.5, 0.5, anchors=anchors)
    got.backward()
    ref.backward()
    assert got.item() == pytest.approx(ref.item(), rel=1e-10)
    torch.testing.assert_close(emb.grad, emb_ref.grad)


def test_batched_over_heads_equals_per_head():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(30, 6, generator=g, dtype=torch.float64)
    bank = HeadBank([Scale(4, 2), Scale(10, 1)], in_dim=6, out_dim=4).double()
    with torch.no_grad():
        bank.L.add_(0.2 * torch.randn(bank.L.shape, generator=g, dtype=torch.float64))
    labels = torch.stack([torch.arange(30) // 4, (torch.arange(30) + 2) // 4, torch.arange(30) // 10])
    targets = select_target_neighbours(x, labels, 3)
    loss_fn = LMNNLoss(3, margin=1.0, max_chunk_elements=50)
    losses = per_head(loss_fn, bank.embed(x), labels, targets)
    assert losses.shape == (3,)
    losses.sum().backward()
    single_grads = []
    for h, key in enumerate(bank.keys):
        head = bank.head(key)
        single = loss_fn(head(x), labels[h], targets[h])
        assert single.item() == pytest.approx(losses[h].item(), rel=1e-10)
        single.backward()
        torch.testing.assert_close(bank.L.grad[h], head.L.grad)
        single_grads.append(head.L.grad)
    # the loss of H heads is the mean of the per-head losses, and so is its gradient
    bank.zero_grad()
    batched = loss_fn(bank.embed(x), labels, targets)
    assert batched.shape == () and torch.equal(batched, losses.detach().mean())
    batched.backward()
    for h, grad in enumerate(single_grads):
        torch.testing.assert_close(bank.L.grad[h], grad / 3)


def test_bad_shapes():
    loss_fn = LMNNLoss()
    with pytest.raises(ValueError, match="labels"):
        loss_fn(torch.randn(2, 5, 3), torch.zeros(3, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="push_weight"):
        LMNNLoss(push_weight=1.5)


def _all_impostors(labels):
    """(H, N, N) every differently-labelled frame as a candidate, -1 elsewhere."""
    n = labels.shape[-1]
    cand = torch.arange(n).expand(*labels.shape, n).clone()
    cand[labels[..., :, None] == labels[..., None, :]] = -1
    return cand


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_all_frames_as_candidates_equal_dense_and_loop(dtype):
    g = torch.Generator().manual_seed(4)
    x = torch.randn(14, 4, generator=g, dtype=torch.float64)
    labels = torch.tensor([0, 0, 0, 1, 1, 1, 1, 2, 2, 3, 3, 3, 3, 3])
    targets = select_target_neighbours(x, labels, 3)
    anchors = torch.tensor([0, 5, 13, 8, 2])
    loss_fn = LMNNLoss(3, margin=2.0, push_weight=0.4, max_chunk_elements=200)  # chunks of 2 anchors
    e_ref = x.clone().requires_grad_(True)
    ref = loop_loss(e_ref, labels, targets, 2.0, 0.4, anchors=anchors)
    ref.backward()
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    grads = []
    for cand in (None, _all_impostors(labels)):
        emb = x.to(dtype).clone().requires_grad_(True)
        got = loss_fn(emb, labels, targets, anchors=anchors, candidates=cand)
        got.backward()
        assert got.item() == pytest.approx(ref.item(), rel=tol)
        torch.testing.assert_close(emb.grad.double(), e_ref.grad, rtol=tol, atol=tol)
        grads.append(emb.grad)
    assert ref.item() > 0 and grads[1].abs().sum() > 0


def test_candidate_loss_equals_dense_at_refresh_on_a_route():
    # A traverse-like problem (random walk + noise, mean adjacent squared step 1, fields of
    # 6 and 12 frames) on a metric moved away from the start, as during training.
    g = torch.Generator().manual_seed(6)
    n, p = 240, 10
    x = torch.cumsum(0.3 * torch.randn(n, p, generator=g), 0) + 0.5 * torch.randn(n, p, generator=g)
    x = (x / (x[1:] - x[:-1]).pow(2).sum(1).mean().sqrt()).double()
    labels = torch.stack([torch.arange(n) // 6, (torch.arange(n) + 3) // 6, torch.arange(n) // 12])
    bank = HeadBank([Scale(6, 2), Scale(12, 1)], in_dim=p).double()
    with torch.no_grad():
        bank.L.add_(0.15 * torch.randn(bank.L.shape, generator=g, dtype=torch.float64))
    targets = select_target_neighbours(x, labels, 3)
    loss_fn = LMNNLoss(3, margin=1.0, max_candidates=64, candidate_slack=1.0)
    emb = bank.embed(x).detach()
    found = loss_fn.find_candidates(emb, labels, targets)
    assert found.n_active > 0 and found.n_missed == 0
    assert (found.index >= 0).sum(-1).double().mean() < n / 4  # far fewer than all frames
    anchors = torch.randperm(n, generator=g)[:100]
    e_dense, e_cand = emb.clone().requires_grad_(True), emb.clone().requires_grad_(True)
    dense = per_head(loss_fn, e_dense, labels, targets, anchors=anchors)
    cand = per_head(loss_fn, e_cand, labels, targets, anchors=anchors, candidates=found.index)
    dense.sum().backward()
    cand.sum().backward()
    torch.testing.assert_close(cand, dense, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(e_cand.grad, e_dense.grad, rtol=1e-10, atol=1e-12)
    # the module takes the same path: its value is the mean of these
    assert torch.equal(loss_fn(emb, labels, targets, anchors=anchors, candidates=found.index),
                       cand.detach().mean())
    # without slack the set still holds every active impostor at the search itself
    tight = select_impostor_candidates(emb, labels, targets, 1.0, 0.0, 64)
    assert tight.n_missed == 0 and tight.index.shape[-1] <= found.index.shape[-1]


def test_candidate_arguments_are_checked():
    with pytest.raises(ValueError, match="max_candidates"):
        LMNNLoss(max_candidates=0)
    with pytest.raises(ValueError, match="candidate_slack"):
        LMNNLoss(candidate_slack=-0.1)
    with pytest.raises(TypeError, match="refresh_every"):  # the trainer's schedule, not the loss's
        LMNNLoss(refresh_every=1)
    with pytest.raises(ValueError, match="candidates must be"):
        LMNNLoss()(torch.randn(5, 2), torch.zeros(5, dtype=torch.long), candidates=torch.zeros(4, 2, dtype=torch.long))
