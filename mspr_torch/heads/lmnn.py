"""Large-margin nearest-neighbour loss (Weinberger, Blitzer & Saul 2005).

For every anchor frame i with target neighbours j (its k nearest frames of the
same place field, fixed once in the input space) and every impostor l (a frame
of another field):

    loss_i = (1 - mu) * sum_j d(i, j)  +  mu * sum_j sum_l [margin + d(i, j) - d(i, l)]_+

with d the squared distance between embeddings. This is the objective of the
LMNN paper, pull weighted by (1 - mu) and push by mu (``push_weight``), summed
over targets and impostors, and then **averaged over anchor frames** (divided by
the number of anchors, including anchors without targets) so that its size does
not depend on the batch size. With several heads (H, N, E) the per-head losses
are averaged over heads.

Efficiency: the push term needs d(i, l) for all pairs. It is evaluated on the
current metric in chunks of anchors against all frames (dense (H, A, N) blocks,
never (H, N, N)). Given which triples are active, the loss is linear in the pair
distances, loss = sum_ab w_ab ||e_a - e_b||^2, so its exact gradient
2 * (diag(rowsum + colsum) - W - W^T) E is accumulated in the same pass and no
autograd graph over N^2 pairs is kept. Memory is O(H N E + chunk).
"""

from __future__ import annotations

import torch
from torch import nn

from mspr_torch.heads.mahalanobis import pairwise_sq_dist

#: Default number of elements of one (H, A, N) block (2**24 floats = 64 MiB in float32).
DEFAULT_CHUNK_ELEMENTS = 2**24


def _as_batched(
    emb: torch.Tensor, labels: torch.Tensor, targets: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, bool]:
    squeeze = emb.ndim == 2
    if squeeze:
        emb = emb.unsqueeze(0)  # (N, E) -> (1, N, E)
        if labels.ndim == 1:
            labels = labels.unsqueeze(0)  # (N,) -> (1, N)
        if targets is not None and targets.ndim == 2:
            targets = targets.unsqueeze(0)  # (N, k) -> (1, N, k)
    if emb.ndim != 3:
        raise ValueError(f"emb must be (N, E) or (H, N, E), got {tuple(emb.shape)}")
    h, n, _ = emb.shape
    if labels.ndim == 1:
        labels = labels.unsqueeze(0).expand(h, n)  # shared labels (N,) -> (H, N)
    if tuple(labels.shape) != (h, n):
        raise ValueError(f"labels must be (N,) or (H, N) = ({h}, {n}), got {tuple(labels.shape)}")
    if targets is not None and (targets.ndim != 3 or tuple(targets.shape[:2]) != (h, n)):
        raise ValueError(f"targets must be (H, N, k) with (H, N) = ({h}, {n}), got {tuple(targets.shape)}")
    return emb, labels, targets, squeeze


@torch.no_grad()
def select_target_neighbours(
    x: torch.Tensor,
    labels: torch.Tensor,
    k: int,
    max_chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> torch.Tensor:
    """The k nearest same-label frames of every frame, by Euclidean distance on x.

    Args:
        x: (N, P) input features (targets are fixed in the input space, as in LMNN).
        labels: (N,) long place-field labels, or (H, N) for H tilings at once.
        k: number of target neighbours.
        max_chunk_elements: size of one (H, A, N) distance block.

    Returns:
        (N, k) long (or (H, N, k) for (H, N) labels): indices of the target
        neighbours, nearest first, -1 where a field has fewer than k + 1 frames.
        A frame is never its own target.
    """
    if x.ndim != 2:
        raise ValueError(f"x must be (N, P), got {tuple(x.shape)}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    squeeze = labels.ndim == 1
    lab = labels.unsqueeze(0) if squeeze else labels  # (H, N)
    h, n = lab.shape
    if n != x.shape[0]:
        raise ValueError(f"labels must have N = {x.shape[0]} columns, got {tuple(labels.shape)}")
    lab = lab.to(x.device)
    kk = min(k, n)
    out = torch.full((h, n, k), -1, dtype=torch.long, device=x.device)
    rows = max(1, max_chunk_elements // max(1, h * n))
    for start in range(0, n, rows):
        idx = torch.arange(start, min(n, start + rows), device=x.device)
        d = pairwise_sq_dist(x[idx], x)  # (A, N)
        d = d.unsqueeze(0).expand(h, -1, -1).clone()  # (A, N) -> (H, A, N)
        other = lab[:, idx, None] != lab[:, None, :]  # (H, A, N)
        d.masked_fill_(other, float("inf"))
        d[:, torch.arange(len(idx), device=x.device), idx] = float("inf")  # not itself
        val, ind = d.topk(kk, dim=2, largest=False)  # (H, A, kk), nearest first
        ind[torch.isinf(val)] = -1
        out[:, idx, :kk] = ind
    return out[0] if squeeze else out


def _value_and_grad(
    emb: torch.Tensor,
    labels: torch.Tensor,
    targets: torch.Tensor,
    anchors: torch.Tensor,
    margin: float,
    pull_weight: float,
    push_weight: float,
    max_chunk_elements: int,
    need_grad: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Per-head loss (H,) and its gradient w.r.t. emb (H, N, E), in anchor chunks."""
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


class _LMNNFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, emb, labels, targets, anchors, margin, pull_w, push_w, chunk):
        loss, grad = _value_and_grad(
            emb, labels, targets, anchors, margin, pull_w, push_w, chunk, ctx.needs_input_grad[0]
        )
        ctx.save_for_backward(grad if grad is not None else emb.new_zeros(()))
        return loss

    @staticmethod
    def backward(ctx, grad_out):  # grad_out: (H,)
        (grad,) = ctx.saved_tensors
        g = grad_out.view(-1, 1, 1) * grad if ctx.needs_input_grad[0] else None
        return g, None, None, None, None, None, None, None


class LMNNLoss(nn.Module):
    """LMNN pull/push loss on embeddings with place-field labels.

    Args:
        k_targets: target neighbours per frame (used when ``targets`` is not given).
        margin: hinge margin, in squared-distance units.
        push_weight: mu in [0, 1]; pull is weighted by (1 - mu), push by mu.
        max_chunk_elements: size of one (H, A, N) block of the impostor search.
    """

    def __init__(
        self,
        k_targets: int = 3,
        margin: float = 1.0,
        push_weight: float = 0.5,
        max_chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
    ) -> None:
        super().__init__()
        if k_targets < 1:
            raise ValueError(f"k_targets must be >= 1, got {k_targets}")
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        if not 0.0 <= push_weight <= 1.0:
            raise ValueError(f"push_weight must be in [0, 1], got {push_weight}")
        if max_chunk_elements < 1:
            raise ValueError(f"max_chunk_elements must be >= 1, got {max_chunk_elements}")
        self.k_targets = int(k_targets)
        self.margin = float(margin)
        self.push_weight = float(push_weight)
        self.max_chunk_elements = int(max_chunk_elements)

    def per_head(
        self,
        emb: torch.Tensor,
        labels: torch.Tensor,
        targets: torch.Tensor | None = None,
        anchors: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Loss of each head.

        Args:
            emb: (H, N, E) embeddings of H heads (or (N, E) for one head).
            labels: (H, N) long place-field labels per head (or (N,) shared).
            targets: (H, N, k) long target neighbours from :func:`select_target_neighbours`
                on the *input* features, -1 padded. None: selected here from
                ``emb.detach()`` (the current metric, which is the input space only
                while the heads are at their Euclidean start).
            anchors: (A,) long frame indices whose terms are summed (a mini-batch of
                anchors against all N frames); None for all frames.

        Returns:
            (H,) losses (shape (1,) for (N, E) input), each averaged over the anchors.
        """
        emb, labels, targets, _ = _as_batched(emb, labels, targets)
        labels = labels.to(emb.device)
        if targets is None:
            targets = torch.stack(
                [
                    select_target_neighbours(e, lab, self.k_targets, self.max_chunk_elements)
                    for e, lab in zip(emb.detach(), labels)
                ]
            )
        targets = targets.to(emb.device)
        n = emb.shape[1]
        if anchors is None:
            anchors = torch.arange(n, device=emb.device)
        else:
            anchors = anchors.to(emb.device).reshape(-1)
            if anchors.numel() and (anchors.min() < 0 or anchors.max() >= n):
                raise ValueError(f"anchors must index frames 0..{n - 1}")
        # Hinge activity is decided on distances: keep them out of reduced precision.
        with torch.autocast(device_type=emb.device.type, enabled=False):
            work = emb if emb.dtype in (torch.float32, torch.float64) else emb.float()
            return _LMNNFunction.apply(
                work,
                labels,
                targets,
                anchors,
                self.margin,
                1.0 - self.push_weight,
                self.push_weight,
                self.max_chunk_elements,
            )

    def forward(
        self,
        emb: torch.Tensor,
        labels: torch.Tensor,
        targets: torch.Tensor | None = None,
        anchors: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Scalar loss: :meth:`per_head` averaged over heads. Same arguments."""
        return self.per_head(emb, labels, targets, anchors).mean()

    def extra_repr(self) -> str:
        return f"k_targets={self.k_targets}, margin={self.margin}, push_weight={self.push_weight}"
