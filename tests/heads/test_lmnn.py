"""LMNN loss against a plain triple loop; target and impostor-candidate selection; gradients."""

from __future__ import annotations

import pytest
import torch

from mspr_torch.heads import HeadBank, LMNNLoss, select_impostor_candidates, select_target_neighbours
from mspr_torch.scales import Scale


def loop_targets(x, labels, k):
    n = x.shape[0]
    out = torch.full((n, k), -1, dtype=torch.long)
    for i in range(n):
        cands = [(float(((x[i] - x[j]) ** 2).sum()), j) for j in range(n)
                 if j != i and labels[j] == labels[i]]
        cands.sort()
        for t, (_, j) in enumerate(cands[:k]):
            out[i, t] = j
    return out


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


def test_select_targets_matches_loop():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(15, 4, generator=g, dtype=torch.float64)
    labels = torch.tensor([0] * 5 + [1] * 2 + [2] * 1 + [3] * 7)
    got = select_target_neighbours(x, labels, 3)
    assert torch.equal(got, loop_targets(x, labels, 3))
    assert (got[5:7, 1:] == -1).all() and (got[7] == -1).all()  # small fields are padded
    # (H, N) labels: per head equals the single-head result
    labels2 = torch.stack([labels, torch.arange(15) // 4])
    both = select_target_neighbours(x, labels2, 3, max_chunk_elements=7)  # forces chunking
    assert torch.equal(both[0], got)
    assert torch.equal(both[1], loop_targets(x, labels2[1], 3))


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
    per_head = loss_fn.per_head(bank.embed(x), labels, targets)
    assert per_head.shape == (3,)
    per_head.sum().backward()
    for h, key in enumerate(bank.keys):
        head = bank.head(key)
        single = loss_fn(head(x), labels[h], targets[h])
        assert single.item() == pytest.approx(per_head[h].item(), rel=1e-10)
        single.backward()
        torch.testing.assert_close(bank.L.grad[h], head.L.grad)
    assert loss_fn(bank.embed(x), labels, targets).item() == pytest.approx(per_head.mean().item())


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


def test_candidate_search_matches_loop():
    g = torch.Generator().manual_seed(5)
    x = torch.randn(20, 3, generator=g, dtype=torch.float64)
    labels = torch.arange(20) // 4
    targets = select_target_neighbours(x, labels, 2)
    margin, slack = 1.0, 0.5
    found = select_impostor_candidates(x, labels, targets, margin, slack, max_candidates=20,
                                       max_chunk_elements=30)
    d = torch.cdist(x, x) ** 2
    n_active = 0
    for i in range(20):
        thr = (max(d[i, j] for j in targets[i].tolist()) + margin) * (1 + slack)
        want = sorted((d[i, l].item(), l) for l in range(20) if labels[l] != labels[i] and d[i, l] < thr)
        got = [l for l in found.index[i].tolist() if l >= 0]
        assert got == [l for _, l in want]  # all impostors in the radius, nearest first
        n_active += sum(int(d[i, l] < d[i, j] + margin) for j in targets[i].tolist()
                        for l in range(20) if labels[l] != labels[i])
    assert found.n_active == n_active > 0 and found.n_missed == 0 and found.n_overflow == 0
    # a cap of 2 keeps the 2 nearest and counts the active terms it loses
    capped = select_impostor_candidates(x, labels, targets, margin, slack, max_candidates=2)
    assert capped.index.shape == (20, 2)
    assert torch.equal(capped.index, found.index[:, :2])
    assert capped.n_overflow > 0 and 0 < capped.n_missed < n_active
    # staleness: the capped set judged as "previous" misses exactly what it misses now
    again = select_impostor_candidates(x, labels, targets, margin, slack, 20, previous=capped.index)
    assert again.n_missed_previous == capped.n_missed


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
    dense = loss_fn.per_head(e_dense, labels, targets, anchors=anchors)
    cand = loss_fn.per_head(e_cand, labels, targets, anchors=anchors, candidates=found.index)
    dense.sum().backward()
    cand.sum().backward()
    torch.testing.assert_close(cand, dense, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(e_cand.grad, e_dense.grad, rtol=1e-10, atol=1e-12)
    # without slack the set still holds every active impostor at the search itself
    tight = select_impostor_candidates(emb, labels, targets, 1.0, 0.0, 64)
    assert tight.n_missed == 0 and tight.index.shape[-1] <= found.index.shape[-1]


def test_candidate_arguments_are_checked():
    with pytest.raises(ValueError, match="max_candidates"):
        LMNNLoss(max_candidates=0)
    with pytest.raises(ValueError, match="refresh_every"):
        LMNNLoss(refresh_every=0)
    with pytest.raises(ValueError, match="refresh_tolerance"):
        LMNNLoss(refresh_tolerance=2.0)
    with pytest.raises(ValueError, match="max_refresh_every"):
        LMNNLoss(refresh_every=4, refresh_tolerance=1e-3, max_refresh_every=2)
    assert LMNNLoss(refresh_every=10).refresh_every == 10  # a fixed interval has no upper bound
    with pytest.raises(ValueError, match="candidates must be"):
        LMNNLoss()(torch.randn(5, 2), torch.zeros(5, dtype=torch.long), candidates=torch.zeros(4, 2, dtype=torch.long))


def test_select_targets_within_fields_of_any_layout():
    # Fields of different sizes, not contiguous in frame order, one frame alone: the
    # per-field search equals the search over all frames.
    g = torch.Generator().manual_seed(7)
    x = torch.randn(40, 5, generator=g, dtype=torch.float64)
    labels = torch.randint(0, 6, (40,), generator=g)
    labels[17] = 9  # a field of one frame: no target
    got = select_target_neighbours(x, labels, 4, max_chunk_elements=50)  # forces field chunks
    assert torch.equal(got, loop_targets(x, labels, 4))
    assert (got[17] == -1).all()


def test_candidate_search_counts_capped_rows_and_staleness_like_a_loop():
    g = torch.Generator().manual_seed(8)
    x = torch.randn(30, 3, generator=g, dtype=torch.float64)
    labels = torch.stack([torch.arange(30) // 5, (torch.arange(30) + 2) // 5])
    targets = select_target_neighbours(x, labels, 2)
    margin, slack, cap = 1.0, 0.3, 3
    prev = torch.randint(-1, 30, (2, 30, 4), generator=g)
    found = select_impostor_candidates(x.expand(2, -1, -1), labels, targets, margin, slack, cap, previous=prev,
                                       max_chunk_elements=100)
    d = torch.cdist(x, x) ** 2
    n_active = n_missed = n_prev = n_over = 0
    for h in range(2):
        for i in range(30):
            tj = [j for j in targets[h, i].tolist() if j >= 0]
            imp = [l for l in range(30) if labels[h, l] != labels[h, i]]
            radius = (max(d[i, j] for j in tj) + margin) * (1 + slack)
            inside = sorted((d[i, l].item(), l) for l in imp if d[i, l] < radius)
            n_over += len(inside) > cap
            kept = [l for _, l in inside[:cap]]
            assert [l for l in found.index[h, i].tolist() if l >= 0] == kept
            for j in tj:
                for l in imp:
                    if d[i, l] < d[i, j] + margin:
                        n_active += 1
                        n_missed += l not in kept
                        n_prev += l not in prev[h, i].tolist()
    assert n_over > 0 and n_missed > 0
    assert (found.n_active, found.n_missed, found.n_missed_previous, found.n_overflow) == (
        n_active, n_missed, n_prev, n_over)
