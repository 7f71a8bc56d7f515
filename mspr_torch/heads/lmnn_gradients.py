"""Value and exact gradient of the LMNN loss, without an autograd graph over pairs.

Given which triples (anchor i, target j, impostor l) are active, the loss is linear in
the pair distances, loss = sum_ab w_ab ||e_a - e_b||^2, so its exact gradient
2 (diag(rowsum + colsum) - W - W^T) E is accumulated in the same pass as the value and
no autograd graph over N^2 pairs is kept (:class:`.lmnn_function.LMNNFunction` hands it
to autograd). Two kernels:

* :func:`dense_value_and_grad`: every frame is a possible impostor. Anchors are taken
  in chunks against all frames (dense (H, A, N) blocks, never (H, N, N)); memory is
  O(H N E + chunk).
* :func:`candidate_value_and_grad`: impostors restricted to candidates
  (:func:`.neighbours.select_impostor_candidates`). Inner products come from one
  sampled sparse product on the (anchor, target or candidate) pattern and the gradient
  from two compressed-sparse-row products (W and W^T), so a step costs O(H A (k + K) E) and never forms an
  (H, A, k + K, E) block.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class LMNNObjective:
    """The constants of the LMNN objective (Weinberger, Blitzer & Saul 2005).

    loss_i = (1 - mu) sum_j d(i, j) + mu sum_j sum_l [margin + d(i, j) - d(i, l)]_+

    Attributes:
        margin: hinge margin, in squared-distance units.
        push_weight: mu in [0, 1]; the pull is weighted by 1 - mu (:attr:`pull_weight`).
    """

    margin: float
    push_weight: float

    @property
    def pull_weight(self) -> float:
        """1 - mu."""
        return 1.0 - self.push_weight


def dense_value_and_grad(
    emb: torch.Tensor,
    labels: torch.Tensor,
    targets: torch.Tensor,
    anchors: torch.Tensor,
    objective: LMNNObjective,
    max_chunk_elements: int,
    need_grad: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Per-head loss and its gradient, every frame a possible impostor, in anchor chunks.

    Args:
        emb: (H, N, E) float32 or float64 embeddings.  labels: (H, N) long.
        targets: (H, N, k) long target neighbours, -1 padded.
        anchors: (A,) long frames whose terms are summed.
        objective: margin and weights.
        max_chunk_elements: size of one (H, A, N) block.
        need_grad: whether to accumulate the gradient.

    Returns:
        ((H,) losses averaged over the anchors, (H, N, E) their gradient w.r.t. ``emb``,
        or None without ``need_grad``).
    """
    margin, pull_weight, push_weight = objective.margin, objective.pull_weight, objective.push_weight
    h, n, e = emb.shape
    k = targets.shape[2]
    loss = emb.new_zeros(h)
    grad = torch.zeros_like(emb) if need_grad else None
    col_w = emb.new_zeros(h, n)  # column sums of W, accumulated over chunks
    sq = (emb * emb).sum(-1)  # (H, N)
    emb_t = emb.transpose(1, 2)  # (H, E, N)
    rows = max(1, max_chunk_elements // max(1, h * n))
    for start in range(0, anchors.numel(), rows):
        ac = anchors[start : start + rows]  # (A,)
        a = ac.numel()
        ea = emb[:, ac]  # (H, A, E)
        d = (sq[:, ac, None] + sq[:, None, :] - 2.0 * torch.bmm(ea, emb_t)).clamp_min_(0.0)  # (H, A, N)
        tgt = targets[:, ac]  # (H, A, k)
        valid = tgt >= 0
        tgt_safe = torch.where(valid, tgt, ac.view(1, a, 1).expand(h, a, k))
        d_t = torch.where(valid, d.gather(2, tgt_safe), d.new_zeros(()))  # (H, A, k)
        loss += pull_weight * d_t.sum((1, 2))
        w_t = pull_weight * valid.to(emb.dtype)  # (H, A, k) weight of each target pair
        other = labels[:, ac, None] != labels[:, None, :]  # (H, A, N) impostor candidates
        w = d.new_zeros(h, a, n)  # (H, A, N) weight of each (anchor, frame) pair
        for j in range(k):
            thr = (d_t[:, :, j] + margin).unsqueeze(-1)  # (H, A, 1)
            # hinge active <=> margin + d_ij - d_il > 0 <=> d_il < d_ij + margin
            active = other & (d < thr) & valid[:, :, j : j + 1]  # (H, A, N)
            act_f = active.to(emb.dtype)
            loss += push_weight * ((thr - d) * act_f).sum((1, 2))
            w -= push_weight * act_f
            w_t[:, :, j] += push_weight * act_f.sum(-1)
        if not need_grad:
            continue
        # Target pairs have the same label, so their impostor weight is 0 and they can be
        # written, not added; invalid targets point at the anchor itself with weight 0.
        w.scatter_(2, tgt_safe, w_t * valid.to(emb.dtype))
        row_w = w.sum(-1)  # (H, A)
        col_w += w.sum(1)
        # d/de_a sum_b w_ab |e_a - e_b|^2 (a as row) = 2 (rowsum_a e_a - (W E)_a)
        grad[:, ac] += 2.0 * (row_w.unsqueeze(-1) * ea - torch.bmm(w, emb))
        # ... (b as column) = 2 (colsum_b e_b - (W^T E)_b); the colsum part is added at the end
        grad -= 2.0 * torch.bmm(w.transpose(1, 2), ea)  # (H, N, A) @ (H, A, E)
    if need_grad:
        grad += 2.0 * col_w.unsqueeze(-1) * emb
    scale = 1.0 / max(1, anchors.numel())
    return loss * scale, (grad * scale if need_grad else None)


def candidate_value_and_grad(
    emb: torch.Tensor,
    labels: torch.Tensor,
    targets: torch.Tensor,
    candidates: torch.Tensor,
    anchors: torch.Tensor,
    objective: LMNNObjective,
    max_chunk_elements: int,
    need_grad: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """As :func:`dense_value_and_grad`, impostors restricted to ``candidates`` (H, N, K), -1 padded.

    The valid (anchor, target) and (anchor, candidate) pairs of a chunk form a sparse
    (H A, H N) pattern over the flattened heads. Their inner products come from one
    sampled matrix product (``sampled_addmm``, d = |e_a|^2 + |e_b|^2 - 2 e_a.e_b, the
    form of the dense path), and the gradient of sum_ab w_ab |e_a - e_b|^2 is
    2 (diag(rowsum + colsum) - W - W^T) E with two CSR products, so no
    (H, A, k + K, E) block is ever formed. ``max_chunk_elements`` bounds one
    (H, A, k, K) block of hinges.
    """
    margin, pull_weight, push_weight = objective.margin, objective.pull_weight, objective.push_weight
    h, n, e = emb.shape
    k, kc = targets.shape[2], candidates.shape[2]
    dev = emb.device
    loss = emb.new_zeros(h)
    flat = emb.reshape(h * n, e)  # (H*N, E)
    sq = (emb * emb).sum(-1).reshape(-1)  # (H*N,)
    head_off = (torch.arange(h, device=dev) * n).view(h, 1, 1)  # row of frame 0 of each head
    diag = emb.new_zeros(h * n) if need_grad else None  # rowsum + colsum of W
    anchor_rows, row_counts, pair_cols, pair_w = [], [], [], []  # W's rows: one per (head, anchor)
    rows = max(1, max_chunk_elements // max(1, h * (k + kc) * max(1, k)))
    for start in range(0, anchors.numel(), rows):
        ac = anchors[start : start + rows]  # (A,)
        a = ac.numel()
        nb = torch.cat([targets[:, ac], candidates[:, ac]], dim=2)  # (H, A, k + K)
        valid = nb >= 0
        col = nb.clamp_min(0) + head_off  # (H, A, k + K) rows of flat
        # candidates are impostors by construction; the label check keeps given sets honest
        lab_a = labels[:, ac]  # (H, A)
        lab_c = labels.reshape(-1)[col[:, :, k:].reshape(-1)].view(h, a, kc)
        valid[:, :, k:] &= lab_c != lab_a.unsqueeze(-1)
        row = ac.view(1, a) + head_off.view(h, 1)  # (H, A) rows of flat of the anchors
        # sampled inner products on the pattern of valid pairs (CSR, row-major order)
        counts = valid.reshape(h * a, -1).sum(1)  # (H*A,)
        crow = torch.zeros(h * a + 1, dtype=torch.long, device=dev)
        crow[1:] = torch.cumsum(counts, 0)
        cols_v = col[valid]  # (nnz,)
        ea = flat[row.reshape(-1)]  # (H*A, E)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", ".*Sparse CSR tensor support is in beta.*")
            pattern = torch.sparse_csr_tensor(crow, cols_v, emb.new_ones(cols_v.numel()),
                                              size=(h * a, h * n), check_invariants=False)
            dots = torch.sparse.sampled_addmm(pattern, ea, flat.T, beta=0.0).values()  # (nnz,)
        rows_v = row.unsqueeze(-1).expand(h, a, k + kc)[valid]  # (nnz,)
        d = emb.new_zeros(h, a, k + kc)
        d[valid] = (sq[rows_v] + sq[cols_v] - 2.0 * dots).clamp_min(0.0)
        d_t, d_c = d[:, :, :k], d[:, :, k:]  # (H, A, k), (H, A, K)
        v_t, v_c = valid[:, :, :k], valid[:, :, k:]
        hinge = margin + d_t.unsqueeze(-1) - d_c.unsqueeze(-2)  # (H, A, k, K)
        active = (hinge > 0) & v_t.unsqueeze(-1) & v_c.unsqueeze(-2)
        act_f = active.to(emb.dtype)
        loss += pull_weight * (d_t * v_t).sum((1, 2)) + push_weight * (hinge * act_f).sum((1, 2, 3))
        if not need_grad:
            continue
        w = torch.cat([pull_weight * v_t.to(emb.dtype) + push_weight * act_f.sum(-1),  # (H, A, k)
                       -push_weight * act_f.sum(-2)], dim=2)[valid]  # (nnz,) weight of each pair
        diag.index_add_(0, rows_v, w)
        diag.index_add_(0, cols_v, w)
        anchor_rows.append(row.reshape(-1))
        row_counts.append(counts)
        pair_cols.append(cols_v)
        pair_w.append(w)
    scale = 1.0 / max(1, anchors.numel())
    if not need_grad:
        return loss * scale, None
    grad = flat * (2.0 * scale * diag).unsqueeze(-1)  # 2 scale diag(rowsum + colsum) E
    _subtract_pair_products(grad, torch.cat(anchor_rows), torch.cat(row_counts), torch.cat(pair_cols),
                            torch.cat(pair_w), flat, 2.0 * scale)
    return loss * scale, grad.view(h, n, e)


def _subtract_pair_products(
    out: torch.Tensor,
    anchor_rows: torch.Tensor,
    counts: torch.Tensor,
    cols: torch.Tensor,
    w: torch.Tensor,
    flat: torch.Tensor,
    alpha: float,
) -> None:
    """out -= alpha (W + W^T) flat, W given row by row as compressed sparse rows.

    W has one row per (head, anchor) of the chunks, in order, holding its pairs: the
    layout the chunks produce, so W is compressed rows as it stands and W^T needs one
    sort of the columns. Two CSR products (MKL / cuSPARSE) replace a COO product, which
    coalesces (sorts and sums duplicates of) all 2 nnz entries first: about half the time.

    Args:
        out: (M, E) accumulated in place (M = H N flattened frames).
        anchor_rows: (R,) long row of ``flat`` of each of W's rows.
        counts: (R,) long pairs in each of W's rows; the pairs are in row order.
        cols: (nnz,) long column (row of ``flat``) of each pair.  w: (nnz,) weights.
        flat: (M, E) the embeddings.  alpha: the factor.
    """
    m, r = flat.shape[0], anchor_rows.numel()
    crow = torch.zeros(r + 1, dtype=torch.long, device=flat.device)
    crow[1:] = torch.cumsum(counts, 0)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*Sparse CSR tensor support is in beta.*")
        rows_w = torch.sparse_csr_tensor(crow, cols, w, size=(r, m), check_invariants=False)
        out.index_add_(0, anchor_rows, torch.sparse.mm(rows_w, flat), alpha=-alpha)  # W flat, on W's rows
        order = torch.argsort(cols)  # W^T by rows: the pairs grouped by column
        crow_t = torch.zeros(m + 1, dtype=torch.long, device=flat.device)
        crow_t[1:] = torch.cumsum(torch.bincount(cols, minlength=m), 0)
        which = torch.repeat_interleave(torch.arange(r, device=flat.device), counts)  # (nnz,) W's row of each pair
        cols_w = torch.sparse_csr_tensor(crow_t, which[order], w[order], size=(m, r), check_invariants=False)
        out.sub_(torch.sparse.mm(cols_w, flat[anchor_rows]), alpha=alpha)  # W^T flat
