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

Efficiency. Dense search (``max_candidates=None``): the push term needs d(i, l)
for all pairs. It is evaluated on the current metric in chunks of anchors against
all frames (dense (H, A, N) blocks, never (H, N, N)). Given which triples are
active, the loss is linear in the pair distances, loss = sum_ab w_ab ||e_a - e_b||^2,
so its exact gradient 2 * (diag(rowsum + colsum) - W - W^T) E is accumulated in
the same pass and no autograd graph over N^2 pairs is kept. Memory is
O(H N E + chunk).

Candidate (active-set) search, the default: as in the LMNN solver of Weinberger &
Saul (2009, §"solver"), the impostors of every (head, anchor) are searched densely
only now and then, on the current metric (:func:`select_impostor_candidates`):
every differently-labelled frame l with

    d(i, l) < (1 + slack) * (max_j d(i, j) + margin)

(at most ``max_candidates`` of them, the nearest), stored as an (H, N, K) index.
Steps evaluate targets and hinges only on these, gathered as (H, A, k + K) pairs,
so a step costs O(H A (k + K) E) instead of O(H A N E). The objective is the same;
the candidate loss and gradient *equal* the dense ones whenever every impostor
with margin + d(i, j) - d(i, l) > 0 under the current metric is a candidate.
That holds at the refresh itself unless the cap K was hit (reported as
``ImpostorCandidates.n_missed``), and stays true between refreshes while every
squared distance changes by a factor within [1 / sqrt(1 + slack), sqrt(1 + slack)]
(a non-candidate then still has d(i, l) >= d(i, j) + margin for every target).
The slack is relative because a step of the metric L -> L (I + Delta) scales
distances, it does not shift them. Whether that held is measured at the next
refresh (``n_missed_previous``). K = N (or
``max_candidates=None``) is the dense loss exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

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


@dataclass(frozen=True, eq=False)
class ImpostorCandidates:
    """Impostor candidates of every (head, frame), found by :func:`select_impostor_candidates`.

    Attributes:
        index: (H, N, K) long frame indices, nearest first, -1 padded; K is the
            largest count over all (head, frame) rows, at most ``max_candidates``.
        n_active: hinge terms (anchor, target, impostor) active on the metric of the search.
        n_missed: of those, terms whose impostor is not in ``index`` (non-zero only
            where a row had more than ``max_candidates`` frames in its radius).
        n_missed_previous: of those, terms whose impostor was not in the previous
            candidate set (how stale it had become); None without a previous set.
        n_overflow: (head, frame) rows whose radius held more than ``max_candidates`` frames.
    """

    index: torch.Tensor
    n_active: int
    n_missed: int
    n_missed_previous: int | None
    n_overflow: int


@torch.no_grad()
def select_impostor_candidates(
    emb: torch.Tensor,
    labels: torch.Tensor,
    targets: torch.Tensor,
    margin: float,
    slack: float,
    max_candidates: int,
    previous: torch.Tensor | None = None,
    max_chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> ImpostorCandidates:
    """Dense search, on the current metric, of the impostors every step has to consider.

    The candidates of frame i are the differently-labelled frames l with
    d(i, l) < (1 + slack) (max_j d(i, j) + margin) (j over its valid targets), the
    ``max_candidates`` nearest of them if there are more. Frames without a valid
    target have no hinge term and no candidate.

    Args:
        emb: (H, N, E) embeddings (or (N, E)).
        labels: (H, N) long labels (or (N,)).
        targets: (H, N, k) long target neighbours, -1 padded (or (N, k)).
        margin: hinge margin of the loss.
        slack: relative extra radius (>= 0), so the set stays complete while the
            metric moves between searches (see the module docstring).
        max_candidates: K, the cap per (head, frame).
        previous: (H, N, K') the candidates in use until now, for ``n_missed_previous``.
        max_chunk_elements: size of one (H, A, N) distance block.

    Returns:
        :class:`ImpostorCandidates` (index (N, K) for (N, E) input).
    """
    if max_candidates < 1:
        raise ValueError(f"max_candidates must be >= 1, got {max_candidates}")
    if slack < 0:
        raise ValueError(f"slack must be >= 0, got {slack}")
    emb, labels, targets, squeeze = _as_batched(emb, labels, targets)
    if targets is None:
        raise ValueError("targets must be given")
    if previous is not None and previous.ndim == 2:
        previous = previous.unsqueeze(0)  # (N, K') -> (1, N, K')
    labels, targets = labels.to(emb.device), targets.to(emb.device)
    emb = emb.detach()
    if emb.dtype not in (torch.float32, torch.float64):
        emb = emb.float()
    h, n, _ = emb.shape
    kk = min(max_candidates, n)
    out = torch.full((h, n, kk), -1, dtype=torch.long, device=emb.device)
    count_max, n_active, n_missed, n_missed_prev, n_overflow = 0, 0, 0, 0, 0
    sq = (emb * emb).sum(-1)  # (H, N)
    emb_t = emb.transpose(1, 2)  # (H, E, N)
    rows = max(1, max_chunk_elements // max(1, h * n))
    for start in range(0, n, rows):
        ac = torch.arange(start, min(n, start + rows), device=emb.device)  # (A,)
        a = ac.numel()
        d = torch.baddbmm(sq[:, None, :], emb[:, ac], emb_t, alpha=-2.0)  # (H, A, N)
        d.add_(sq[:, ac, None]).clamp_min_(0.0)
        tgt = targets[:, ac]  # (H, A, k)
        valid = tgt >= 0
        d_t = d.gather(2, tgt.clamp_min(0))  # (H, A, k)
        other = labels[:, ac, None] != labels[:, None, :]  # (H, A, N)
        # active terms on this metric: sum_j #{l : d_il < d_ij + margin}
        act_count = torch.zeros(h, a, n, dtype=torch.int32, device=emb.device)  # terms per pair (i, l)
        for j in range(tgt.shape[2]):
            thr = torch.where(valid[:, :, j], d_t[:, :, j] + margin, d.new_tensor(float("-inf")))
            act_count += (other & (d < thr.unsqueeze(-1))).to(torch.int32)
        n_active += int(act_count.sum())
        radius = (torch.where(valid, d_t, d.new_tensor(float("-inf"))).amax(-1) + margin) * (1.0 + slack)  # (H, A)
        inside = other & (d < radius.unsqueeze(-1))  # (H, A, N)
        count = inside.sum(-1)  # (H, A)
        count_max = max(count_max, int(count.max()))
        n_overflow += int((count > kk).sum())
        val, ind = d.masked_fill_(~inside, float("inf")).topk(kk, dim=2, largest=False)  # (H, A, kk)
        ind[torch.isinf(val)] = -1
        out[:, ac] = ind
        covered = act_count.gather(2, ind.clamp_min(0)) * (ind >= 0)  # (H, A, kk)
        n_missed += int(act_count.sum()) - int(covered.sum())
        if previous is not None:
            prev = previous[:, ac].to(emb.device)  # (H, A, K')
            covered = act_count.gather(2, prev.clamp_min(0)) * (prev >= 0)
            n_missed_prev += int(act_count.sum()) - int(covered.sum())
    index = out[:, :, : max(1, min(kk, count_max))].contiguous()  # (H, N, K), -1 padded
    return ImpostorCandidates(
        index=index[0] if squeeze else index,
        n_active=n_active,
        n_missed=n_missed,
        n_missed_previous=n_missed_prev if previous is not None else None,
        n_overflow=n_overflow,
    )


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


def _value_and_grad_candidates(
    emb: torch.Tensor,
    labels: torch.Tensor,
    targets: torch.Tensor,
    candidates: torch.Tensor,
    anchors: torch.Tensor,
    margin: float,
    pull_weight: float,
    push_weight: float,
    max_chunk_elements: int,
    need_grad: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """As :func:`_value_and_grad`, impostors restricted to ``candidates`` (H, N, K)."""
    h, n, e = emb.shape
    k, kc = targets.shape[2], candidates.shape[2]
    loss = emb.new_zeros(h)
    grad = emb.new_zeros(h, n, e) if need_grad else None  # contiguous, for index_add_ on (H*N, E)
    flat = emb.reshape(h * n, e)  # (H*N, E)
    head_off = (torch.arange(h, device=emb.device) * n).view(h, 1, 1)  # row of frame 0 of each head
    rows = max(1, max_chunk_elements // max(1, h * (k + kc) * e))
    for start in range(0, anchors.numel(), rows):
        ac = anchors[start : start + rows]  # (A,)
        a = ac.numel()
        # a row's own labels exclude its candidates from being its targets and vice versa
        nb = torch.cat([targets[:, ac], candidates[:, ac]], dim=2)  # (H, A, k + K)
        valid = nb >= 0
        nb_safe = torch.where(valid, nb, ac.view(1, a, 1))  # invalid -> the anchor itself (d = 0)
        ea = emb[:, ac]  # (H, A, E)
        diff = ea.unsqueeze(2) - flat[(nb_safe + head_off).reshape(-1)].view(h, a, k + kc, e)  # (H, A, k+K, E)
        d = (diff * diff).sum(-1)  # (H, A, k + K)
        d_t, d_c = d[:, :, :k], d[:, :, k:]  # (H, A, k), (H, A, K)
        v_t, v_c = valid[:, :, :k], valid[:, :, k:]
        v_c = v_c & (labels.gather(1, nb_safe[:, :, k:].reshape(h, -1)).view(h, a, kc)
                     != labels[:, ac].unsqueeze(-1))  # candidates are impostors by construction
        hinge = margin + d_t.unsqueeze(-1) - d_c.unsqueeze(-2)  # (H, A, k, K)
        active = (hinge > 0) & v_t.unsqueeze(-1) & v_c.unsqueeze(-2)
        act_f = active.to(emb.dtype)
        loss += pull_weight * (d_t * v_t).sum((1, 2)) + push_weight * (hinge * act_f).sum((1, 2, 3))
        if not need_grad:
            continue
        w = torch.cat([pull_weight * v_t.to(emb.dtype) + push_weight * act_f.sum(-1),  # (H, A, k)
                       -push_weight * act_f.sum(-2)], dim=2)  # (H, A, K)
        # d/de_a w |e_a - e_b|^2 = 2 w (e_a - e_b) = -d/de_b
        g_pair = (2.0 * w).unsqueeze(-1) * diff  # (H, A, k + K, E)
        grad[:, ac] += g_pair.sum(2)
        grad.view(h * n, e).index_add_(0, (nb_safe + head_off).reshape(-1), g_pair.reshape(-1, e), alpha=-1.0)
    scale = 1.0 / max(1, anchors.numel())
    return loss * scale, (grad * scale if need_grad else None)


class _LMNNFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, emb, labels, targets, candidates, anchors, margin, pull_w, push_w, chunk):
        args = (margin, pull_w, push_w, chunk, ctx.needs_input_grad[0])
        if candidates is None:
            loss, grad = _value_and_grad(emb, labels, targets, anchors, *args)
        else:
            loss, grad = _value_and_grad_candidates(emb, labels, targets, candidates, anchors, *args)
        ctx.save_for_backward(grad if grad is not None else emb.new_zeros(()))
        return loss

    @staticmethod
    def backward(ctx, grad_out):  # grad_out: (H,)
        (grad,) = ctx.saved_tensors
        g = grad_out.view(-1, 1, 1) * grad if ctx.needs_input_grad[0] else None
        return g, None, None, None, None, None, None, None, None


class LMNNLoss(nn.Module):
    """LMNN pull/push loss on embeddings with place-field labels.

    Args:
        k_targets: target neighbours per frame (used when ``targets`` is not given).
        margin: hinge margin, in squared-distance units.
        push_weight: mu in [0, 1]; pull is weighted by (1 - mu), push by mu.
        max_chunk_elements: size of one (H, A, N) block of the impostor search (and of
            one (H, A, k + K, E) block of the candidate terms).
        max_candidates: K, impostor candidates kept per (head, frame) between dense
            searches (see the module docstring); None: every step searches densely.
        candidate_slack: relative extra radius of the candidate search: impostors with
            d(i, l) < (1 + slack) (max_j d(i, j) + margin) are kept.
        refresh_every: epochs between dense candidate searches (the trainer also
            searches at the start and on resume).
    """

    def __init__(
        self,
        k_targets: int = 3,
        margin: float = 1.0,
        push_weight: float = 0.5,
        max_chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
        max_candidates: int | None = 64,
        candidate_slack: float = 0.5,
        refresh_every: int = 1,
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
        if max_candidates is not None and max_candidates < 1:
            raise ValueError(f"max_candidates must be >= 1 or None, got {max_candidates}")
        if candidate_slack < 0:
            raise ValueError(f"candidate_slack must be >= 0, got {candidate_slack}")
        if refresh_every < 1:
            raise ValueError(f"refresh_every must be >= 1 (epochs), got {refresh_every}")
        self.k_targets = int(k_targets)
        self.margin = float(margin)
        self.push_weight = float(push_weight)
        self.max_chunk_elements = int(max_chunk_elements)
        self.max_candidates = None if max_candidates is None else int(max_candidates)
        self.candidate_slack = float(candidate_slack)
        self.refresh_every = int(refresh_every)

    def find_candidates(
        self,
        emb: torch.Tensor,
        labels: torch.Tensor,
        targets: torch.Tensor,
        previous: torch.Tensor | None = None,
    ) -> ImpostorCandidates:
        """:func:`select_impostor_candidates` with this loss's margin, slack and cap.

        Args:
            emb: (H, N, E) embeddings on the current metric.  labels: (H, N) long.
            targets: (H, N, k) long.  previous: (H, N, K') candidates used until now.

        Returns:
            :class:`ImpostorCandidates`; with ``max_candidates=None``, the cap is N
            (every impostor in the radius).
        """
        cap = emb.shape[-2] if self.max_candidates is None else self.max_candidates
        return select_impostor_candidates(
            emb, labels, targets, self.margin, self.candidate_slack, cap, previous,
            self.max_chunk_elements,
        )

    def per_head(
        self,
        emb: torch.Tensor,
        labels: torch.Tensor,
        targets: torch.Tensor | None = None,
        anchors: torch.Tensor | None = None,
        candidates: torch.Tensor | None = None,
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
            candidates: (H, N, K) long impostor candidates (``find_candidates(...).index``),
                -1 padded: hinges are evaluated only on these. None: on every frame
                (dense search on the current metric).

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
        h, n = emb.shape[:2]
        if candidates is not None:
            if candidates.ndim == 2:
                candidates = candidates.unsqueeze(0)  # (N, K) -> (1, N, K)
            if candidates.ndim != 3 or tuple(candidates.shape[:2]) != (h, n):
                raise ValueError(
                    f"candidates must be (H, N, K) with (H, N) = ({h}, {n}), got {tuple(candidates.shape)}"
                )
            candidates = candidates.to(emb.device)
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
                candidates,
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
        candidates: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Scalar loss: :meth:`per_head` averaged over heads. Same arguments."""
        return self.per_head(emb, labels, targets, anchors, candidates).mean()

    def extra_repr(self) -> str:
        return (
            f"k_targets={self.k_targets}, margin={self.margin}, push_weight={self.push_weight}, "
            f"max_candidates={self.max_candidates}, candidate_slack={self.candidate_slack}, "
            f"refresh_every={self.refresh_every}"
        )
