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
The search is one batched matrix product per chunk of anchors and one comparison
pass; in-radius pairs are taken as a compact list, and only rows over the cap are
ranked densely. Steps evaluate targets and hinges only on these pairs: their
inner products come from one sampled sparse product on the (anchor, target or
candidate) pattern, and the gradient 2 (diag(rowsum + colsum) - W - W^T) E from
one sparse-dense product, so a step costs O(H A (k + K) E) and never forms an
(H, A, k + K, E) block. The objective is the same;
the candidate loss and gradient *equal* the dense ones whenever every impostor
with margin + d(i, j) - d(i, l) > 0 under the current metric is a candidate.
That holds at the refresh itself unless the cap K was hit (reported as
``ImpostorCandidates.n_missed``), and stays true between refreshes while every
squared distance changes by a factor within [1 / sqrt(1 + slack), sqrt(1 + slack)]
(a non-candidate then still has d(i, l) >= d(i, j) + margin for every target).
The slack is relative because a step of the metric L -> L (I + Delta) scales
distances, it does not shift them. Whether that held is measured at the next
refresh (``n_missed_previous``). K = N (or
``max_candidates=None``) is the dense loss exactly. With ``refresh_tolerance`` set,
the interval between searches adapts to that measurement (doubling while the
replaced set missed at most that fraction of the active terms): an approximation
whose error is the measured fraction, exact where it is 0.

Target neighbours are searched within each place field only (a field of F frames
is one (F, F) block), the same result as a search over all frames.
"""

from __future__ import annotations

import warnings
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

    Targets are searched within each place field only: frames are grouped by label
    (a field of F frames gives one (F, F) block), so the cost is O(N F P) per head
    instead of O(N^2 P). Fields need not be contiguous.

    Args:
        x: (N, P) input features (targets are fixed in the input space, as in LMNN).
        labels: (N,) long place-field labels, or (H, N) for H tilings at once.
        k: number of target neighbours.
        max_chunk_elements: size of one (fields, F, F) distance block.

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
    out = torch.full((h, n, k), -1, dtype=torch.long, device=x.device)
    frames = torch.arange(n, device=x.device)
    for hh in range(h):
        # frames grouped by field, in frame order within a field: (field, slot) -> frame
        order = torch.sort(lab[hh], stable=True).indices  # (N,)
        _, sizes = torch.unique_consecutive(lab[hh, order], return_counts=True)  # (n_fields,)
        f = int(sizes.max())
        if f < 2:
            continue
        start = torch.cumsum(sizes, 0) - sizes  # (n_fields,) first sorted position of each field
        field = torch.repeat_interleave(torch.arange(sizes.numel(), device=x.device), sizes)  # (N,)
        slot = frames - start[field]  # (N,) position within the field
        grid = torch.full((sizes.numel(), f), -1, dtype=torch.long, device=x.device)
        grid[field, slot] = order  # (n_fields, F) frame indices, -1 padded
        kk = min(k, f - 1)
        per = max(1, max_chunk_elements // (f * f))
        for s in range(0, grid.shape[0], per):
            g = grid[s : s + per]  # (B, F)
            d = pairwise_sq_dist(x[g.clamp_min(0)], x[g.clamp_min(0)])  # (B, F, F)
            d.masked_fill_((g < 0).unsqueeze(1), float("inf"))  # padding is never a target
            d.diagonal(dim1=1, dim2=2).fill_(float("inf"))  # not itself
            val, ind = d.topk(kk, dim=2, largest=False)  # (B, F, kk), nearest first
            nb = g.gather(1, ind.reshape(g.shape[0], -1)).view_as(ind)  # slots -> frames
            nb[torch.isinf(val)] = -1
            rows = g >= 0
            out[hh, g[rows], :kk] = nb[rows]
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

    Each chunk of anchors costs one batched matrix product against all frames and
    one comparison pass; the in-radius pairs are then taken as a compact list
    (``nonzero``), sorted by (row, distance), and only rows over the cap are ranked
    densely. Active hinge terms (every active impostor lies inside the radius) are
    counted on the compact list.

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
    dev = emb.device
    h, n, _ = emb.shape
    kk = min(max_candidates, n)
    inf = float("inf")
    out = torch.full((h, n, kk), -1, dtype=torch.long, device=dev)
    count_max, n_active, n_missed, n_missed_prev, n_overflow = 0, 0, 0, 0, 0
    prev_keys = None
    if previous is not None:
        prev = previous.to(dev)
        rows = torch.arange(h * n, device=dev).view(h, n, 1)  # (H, N, 1) global row h * N + i
        prev_keys = (rows * n + prev)[prev >= 0]  # keys (h N + i) N + l of the previous pairs
    sq = (emb * emb).sum(-1)  # (H, N)
    emb_t = emb.transpose(1, 2)  # (H, E, N)
    chunk = max(1, max_chunk_elements // max(1, h * n))
    for start in range(0, n, chunk):
        ac = torch.arange(start, min(n, start + chunk), device=dev)  # (A,)
        a = ac.numel()
        # |e_l|^2 - 2 e_i.e_l; |e_i|^2 is added only where a value is needed
        d = torch.baddbmm(sq[:, None, :], emb[:, ac], emb_t, alpha=-2.0)  # (H, A, N)
        sq_a = sq[:, ac]  # (H, A)
        tgt = targets[:, ac]  # (H, A, k)
        valid = tgt >= 0
        d_t = (d.gather(2, tgt.clamp_min(0)) + sq_a.unsqueeze(-1)).clamp_min(0.0)  # (H, A, k)
        d_t = torch.where(valid, d_t, d.new_tensor(-inf))  # invalid targets: no hinge
        radius = (d_t.amax(-1) + margin) * (1.0 + slack)  # (H, A); -inf: no valid target
        d.masked_fill_(labels[:, ac, None] == labels[:, None, :], inf)  # only impostors
        # in-radius impostors as a compact list of (H A, N) positions, grouped by row
        lin = (d < (radius - sq_a).unsqueeze(-1)).view(-1).nonzero().squeeze(1)  # (M,)
        row, li = lin // n, lin % n  # row h * A + anchor
        count = torch.bincount(row, minlength=h * a)  # (H*A,) impostors in the radius
        count_max = max(count_max, int(count.max()) if count.numel() else 0)
        over = count > kk  # rows over the cap
        n_overflow += int(over.sum())
        # rows within the cap keep every in-radius impostor: a padded (H A, kk) list sorted by distance
        pos = torch.arange(row.numel(), device=dev) - (torch.cumsum(count, 0) - count)[row]
        keep = ~over[row]
        row, li, pos, lin = row[keep], li[keep], pos[keep], lin[keep]
        pad_d = d.new_full((h * a, kk), inf)
        pad_i = torch.full((h * a, kk), -1, dtype=torch.long, device=dev)
        pad_d[row, pos] = d.view(-1)[lin] + sq_a.reshape(-1)[row]
        pad_i[row, pos] = li
        pad_d, order = pad_d.sort(dim=1, stable=True)  # nearest first, padding last
        pad_i = pad_i.gather(1, order)
        out[:, ac] = pad_i.view(h, a, kk)
        thr = (d_t + margin).reshape(h * a, 1, -1)  # (H*A, 1, k)
        act = (pad_d.unsqueeze(-1) < thr).sum(-1)  # (H*A, kk) active terms of each kept pair
        n_active += int(act.sum())
        ri, si = act.nonzero(as_tuple=True)
        act_rows = [(ri // a, ri % a, pad_i[ri, si], act[ri, si])]
        if bool(over.any()):
            ov = over.nonzero().squeeze(1)
            oh, oa = ov // a, ov % a
            dv = d[oh, oa]  # (V, N) rows over the cap (same-label frames already at inf)
            outside = dv >= (radius - sq_a)[oh, oa].unsqueeze(-1)
            dd = (dv + sq_a[oh, oa].unsqueeze(-1)).masked_fill_(outside, inf)  # impostors in the radius
            top = dd.topk(kk, dim=1, largest=False).indices  # (V, kk), all inside (count > kk)
            out[oh, ac[oa]] = top
            act_o = (dd.unsqueeze(-1) < (d_t[oh, oa] + margin).unsqueeze(1)).sum(-1)  # (V, N)
            kept = torch.zeros_like(act_o, dtype=torch.bool).scatter_(1, top, True)
            n_active += int(act_o.sum())
            n_missed += int((act_o * ~kept).sum())
            vi, li_o = act_o.nonzero(as_tuple=True)
            act_rows.append((oh[vi], oa[vi], li_o, act_o[vi, li_o]))
        if prev_keys is not None:
            for hh, aa, ll, cnt in act_rows:
                keys = ((hh * n + ac[aa]) * n + ll)
                n_missed_prev += int((cnt * ~torch.isin(keys, prev_keys)).sum())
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
    """As :func:`_value_and_grad`, impostors restricted to ``candidates`` (H, N, K).

    The valid (anchor, target) and (anchor, candidate) pairs of a chunk form a sparse
    (H A, H N) pattern over the flattened heads. Their inner products come from one
    sampled matrix product (``sampled_addmm``, d = |e_a|^2 + |e_b|^2 - 2 e_a.e_b, the
    form of the dense path), and the gradient of sum_ab w_ab |e_a - e_b|^2 is
    2 (diag(rowsum + colsum) - W - W^T) E with one sparse-dense product, so no
    (H, A, k + K, E) block is ever formed.
    """
    h, n, e = emb.shape
    k, kc = targets.shape[2], candidates.shape[2]
    dev = emb.device
    loss = emb.new_zeros(h)
    flat = emb.reshape(h * n, e)  # (H*N, E)
    sq = (emb * emb).sum(-1).reshape(-1)  # (H*N,)
    head_off = (torch.arange(h, device=dev) * n).view(h, 1, 1)  # row of frame 0 of each head
    diag = emb.new_zeros(h * n) if need_grad else None  # rowsum + colsum of W
    pair_rows, pair_cols, pair_w = [], [], []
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
        pair_rows.append(rows_v)
        pair_cols.append(cols_v)
        pair_w.append(w)
    scale = 1.0 / max(1, anchors.numel())
    if not need_grad:
        return loss * scale, None
    r, c, w = torch.cat(pair_rows), torch.cat(pair_cols), torch.cat(pair_w)
    # W + W^T over the flattened heads (duplicates are summed), times E
    sym = torch.sparse_coo_tensor(torch.stack([torch.cat([r, c]), torch.cat([c, r])]), torch.cat([w, w]),
                                  (h * n, h * n), check_invariants=False)
    # 2 scale (diag(rowsum + colsum) - W - W^T) E, in one pass plus one sparse product
    grad = torch.sparse.addmm(flat * (2.0 * scale * diag).unsqueeze(-1), sym, flat, alpha=-2.0 * scale)
    return loss * scale, grad.view(h, n, e)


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
            one (H, A, k, K) block of the candidate hinges).
        max_candidates: K, impostor candidates kept per (head, frame) between dense
            searches (see the module docstring); None: every step searches densely.
        candidate_slack: relative extra radius of the candidate search: impostors with
            d(i, l) < (1 + slack) (max_j d(i, j) + margin) are kept.
        refresh_every: epochs between dense candidate searches (the trainer also
            searches at the start and on resume); the starting interval when
            ``refresh_tolerance`` is set.
        refresh_tolerance: None: a fixed interval. A fraction: the interval adapts;
            after each search it doubles (up to ``max_refresh_every``) when the set it
            replaces missed at most this fraction of the active hinge terms
            (``n_missed_previous / n_active``), and halves otherwise. Steps are then
            exact up to that fraction of terms between searches.
        max_refresh_every: the longest adapted interval, in epochs.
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
        refresh_tolerance: float | None = None,
        max_refresh_every: int = 8,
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
        if refresh_tolerance is not None and not 0.0 <= refresh_tolerance <= 1.0:
            raise ValueError(f"refresh_tolerance must be in [0, 1] or None, got {refresh_tolerance}")
        if refresh_tolerance is not None and max_refresh_every < refresh_every:
            raise ValueError(f"max_refresh_every must be >= refresh_every={refresh_every}, got {max_refresh_every}")
        self.refresh_every = int(refresh_every)
        self.refresh_tolerance = None if refresh_tolerance is None else float(refresh_tolerance)
        self.max_refresh_every = int(max_refresh_every)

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
            f"refresh_every={self.refresh_every}, refresh_tolerance={self.refresh_tolerance}, "
            f"max_refresh_every={self.max_refresh_every}"
        )
