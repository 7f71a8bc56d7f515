"""Target neighbours and impostor candidates of the LMNN loss.

Targets (Weinberger, Blitzer & Saul 2005): the k nearest frames of the same place
field, fixed once in the input space. They are searched within each place field only
(a field of F frames is one (F, F) block), the same result as a search over all frames.

Impostor candidates, the active set of the LMNN solver of Weinberger & Saul (2009,
§"solver"): the impostors of every (head, anchor) are searched densely only now and
then, on the current metric (:func:`select_impostor_candidates`): every
differently-labelled frame l with

    d(i, l) < (1 + slack) * (max_j d(i, j) + margin)

(at most ``max_candidates`` of them, the nearest), stored as an (H, N, K) index. Steps
then evaluate hinges on these pairs only (:mod:`.lmnn_gradients`). The candidate loss
and gradient *equal* the dense ones whenever every impostor with
margin + d(i, j) - d(i, l) > 0 under the current metric is a candidate. That holds at
the search itself unless the cap K was hit (reported as ``ImpostorCandidates.n_missed``),
and stays true between searches while every squared distance changes by a factor
within [1 / sqrt(1 + slack), sqrt(1 + slack)] (a non-candidate then still has
d(i, l) >= d(i, j) + margin for every target). The slack is relative because a step of
the metric L -> L (I + Delta) scales distances, it does not shift them. Whether that
held is measured at the next search (``n_missed_previous``). K = N is the dense loss
exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mspr_torch import matmul
from mspr_torch.distances import gram_sq_dist

#: Default number of elements of one (H, A, N) block (2**24 floats = 64 MiB in float32).
DEFAULT_CHUNK_ELEMENTS = 2**24


def as_batched(
    emb: torch.Tensor, labels: torch.Tensor, targets: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, bool]:
    """The inputs of one head or of H heads, in the batched layout, with their shapes checked.

    Args:
        emb: (N, E) one head, or (H, N, E).
        labels: (N,) shared by all heads, or (H, N).
        targets: (N, k) or (H, N, k) target neighbours, or None.

    Returns:
        (emb (H, N, E), labels (H, N), targets (H, N, k) or None, squeeze): ``squeeze``
        is True when ``emb`` was one (N, E) head.
    """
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
    allowed: torch.Tensor | None = None,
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
        allowed: (N,) bool, the frames that may be targets (e.g. the original reference
            frames when the others are augmented views of them); None: every frame.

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
    if allowed is not None:
        allowed = allowed.to(x.device)
        if allowed.shape != (n,) or allowed.dtype != torch.bool:
            raise ValueError(f"allowed must be a ({n},) bool mask, got {tuple(allowed.shape)} {allowed.dtype}")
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
            d = gram_sq_dist(x[g.clamp_min(0)], x[g.clamp_min(0)])  # (B, F, F)
            d.masked_fill_((g < 0).unsqueeze(1), float("inf"))  # padding is never a target
            d.diagonal(dim1=1, dim2=2).fill_(float("inf"))  # not itself
            if allowed is not None:
                d.masked_fill_((~allowed[g.clamp_min(0)]).unsqueeze(1), float("inf"))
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
            where a row had more than ``max_candidates`` frames in its radius); None when
            the search did not count them (:func:`select_nearest_impostors`).
        n_missed_previous: of those, terms whose impostor was not in the previous
            candidate set (how stale it had become); None without a previous set.
        n_overflow: (head, frame) rows whose radius held more than ``max_candidates`` frames.
    """

    index: torch.Tensor
    n_active: int
    n_missed: int | None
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
    emb, labels, targets, squeeze = as_batched(emb, labels, targets)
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
        d = matmul.baddbmm(sq[:, None, :], emb[:, ac], emb_t, alpha=-2.0)  # (H, A, N)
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


def _field_members(db_labels: torch.Tensor, anchor_labels: torch.Tensor) -> torch.Tensor | None:
    """The database columns of every place field, for masking an anchor's own field by index.

    A comparison of every anchor's label with every column costs a pass over the
    (H, A, D) block; a field holds at most F << D columns.

    Args:
        db_labels: (H, D) long labels 0..n_labels-1 of the database columns.
        anchor_labels: (H, N) long labels of the anchors.

    Returns:
        (H, n_labels, F) long column indices of each field's members, padded with the
        field's first member (masking it twice is harmless); None when some anchor's
        field has no member, which the caller then masks by comparison.
    """
    h, d = db_labels.shape
    if d == 0:
        return None
    n_labels = int(max(db_labels.max(), anchor_labels.max())) + 1
    counts = torch.zeros(h, n_labels, dtype=torch.long, device=db_labels.device)
    counts.scatter_add_(1, db_labels, torch.ones_like(db_labels))  # (H, n_labels)
    if bool((counts.gather(1, anchor_labels) == 0).any()):
        return None
    f = int(counts.max())
    order = torch.sort(db_labels, dim=1, stable=True).indices  # (H, D) columns grouped by field
    first = (torch.cumsum(counts, 1) - counts).clamp_max(d - 1)  # (H, n_labels) each field's first sorted position
    slot = torch.arange(f, device=db_labels.device).clamp_max((counts.unsqueeze(-1) - 1).clamp_min(0))
    return order.gather(1, (first.unsqueeze(-1) + slot).view(h, -1)).view(h, n_labels, f)  # (H, n_labels, F)


@torch.no_grad()
def select_nearest_impostors(
    emb: torch.Tensor,
    labels: torch.Tensor,
    targets: torch.Tensor,
    margin: float,
    max_candidates: int,
    database: torch.Tensor | None = None,
    max_chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
    previous: torch.Tensor | None = None,
) -> ImpostorCandidates:
    """The ``max_candidates`` nearest impostors of every (head, frame), among ``database`` frames.

    A fixed-size alternative to :func:`select_impostor_candidates` for large training
    sets: one (H, A, D) distance block and one ``topk`` per chunk of anchors, with no
    radius bookkeeping. The hinge terms it keeps are exact for a row whose K-th
    candidate lies outside the radius max_j d(i, j) + margin; the rows where it does
    not are counted in ``n_overflow`` (their farthest active impostors are dropped,
    as when the cap of the radius search is hit). ``n_missed`` is not counted (None).
    With ``previous``, ``n_missed_previous`` counts the active terms of the new set
    whose impostor the previous set lacked: how stale that set had become, which the
    adaptive refresh schedule reads.

    Args:
        emb: (H, N, E) embeddings on the current metric.  labels: (H, N) long.
        targets: (H, N, k) long target neighbours, -1 padded.
        margin: hinge margin of the loss (for ``n_active`` and ``n_overflow``).
        max_candidates: K per (head, frame).
        database: (N,) bool, the frames that may be impostors (e.g. the original
            reference frames, with augmented views only as anchors); None: all frames.
        max_chunk_elements: size of one (H, A, D) distance block.
        previous: (H, N, K') the candidates in use until now, for ``n_missed_previous``.

    Returns:
        :class:`ImpostorCandidates` with (H, N, K) ``index`` (-1 where a frame has fewer
        than K impostors, or no valid target).
    """
    if max_candidates < 1:
        raise ValueError(f"max_candidates must be >= 1, got {max_candidates}")
    emb, labels, targets, squeeze = as_batched(emb, labels, targets)
    if targets is None:
        raise ValueError("targets must be given")
    dev = emb.device
    emb = emb.detach()
    if emb.dtype not in (torch.float32, torch.float64):
        emb = emb.float()
    labels, targets = labels.to(dev), targets.to(dev)
    h, n, _ = emb.shape
    if database is not None and database.shape != (n,):
        raise ValueError(f"database must be an ({n},) bool mask, got {tuple(database.shape)}")
    db = torch.arange(n, device=dev) if database is None else database.to(dev).nonzero().squeeze(1)
    # Columns in a fixed random order: along a route, distances fall steadily toward the
    # anchor's own place, and topk's scan then replaces its running K-best at nearly every
    # column (measured 4x slower late in a 2,860-frame route). The result is the same set.
    db = db[torch.randperm(db.numel(), generator=torch.Generator().manual_seed(0)).to(dev)]
    kk = min(max_candidates, db.numel())
    inf = float("inf")
    out = torch.full((h, n, kk), -1, dtype=torch.long, device=dev)
    n_active, n_overflow, n_missed_prev = 0, 0, 0
    if previous is not None:
        if previous.ndim == 2:
            previous = previous.unsqueeze(0)  # (N, K') -> (1, N, K')
        if tuple(previous.shape[:2]) != (h, n):
            raise ValueError(f"previous must be (H, N, K') with (H, N) = ({h}, {n}), got {tuple(previous.shape)}")
        previous = previous.to(dev)
    sq = (emb * emb).sum(-1)  # (H, N)
    db_emb_t = emb[:, db].transpose(1, 2)  # (H, E, D)
    db_lab = labels[:, db]  # (H, D)
    members = _field_members(db_lab, labels)  # (H, n_labels, F) database columns of each field, or None
    # Heads that all embed alike (the identity start of training) share one distance block:
    # one head's product, copied to the others, gives the same values bit for bit.
    shared = h > 1 and all(torch.equal(emb[0], emb[i]) for i in range(1, h))
    chunk = max(1, max_chunk_elements // max(1, h * db.numel()))
    # one block reused by every chunk: a fresh one per chunk costs its page faults each time
    block = emb.new_empty(h * min(chunk, n) * db.numel())
    for start in range(0, n, chunk):
        ac = torch.arange(start, min(n, start + chunk), device=dev)  # (A,)
        sq_a = sq[:, ac]  # (H, A)
        d = block[: h * ac.numel() * db.numel()].view(h, ac.numel(), db.numel())  # (H, A, D)
        if shared:
            matmul.baddbmm(sq[:1, None, db], emb[:1, ac], db_emb_t[:1], alpha=-2.0, out=d[:1])
            d[1:] = d[:1]
        else:
            matmul.baddbmm(sq[:, None, db], emb[:, ac], db_emb_t, alpha=-2.0, out=d)  # minus |e_i|^2
        tgt = targets[:, ac]  # (H, A, k)
        valid = tgt >= 0
        e_t = emb.gather(1, tgt.clamp_min(0).reshape(h, -1, 1).expand(-1, -1, emb.shape[-1]))
        d_t = ((emb[:, ac].unsqueeze(2) - e_t.view(h, ac.numel(), -1, emb.shape[-1])) ** 2).sum(-1)
        d_t = torch.where(valid, d_t, d_t.new_tensor(-inf))  # (H, A, k); invalid: no hinge
        if members is not None:  # only impostors: the anchor's own field out, by index
            own = members.gather(1, labels[:, ac, None].expand(-1, -1, members.shape[-1]))  # (H, A, F)
            d.scatter_(2, own, inf)
        else:
            d.masked_fill_(labels[:, ac, None] == db_lab[:, None, :], inf)
        val, pos = d.topk(kk, dim=2, largest=False)  # (H, A, K), nearest first
        val = val + sq_a.unsqueeze(-1)
        idx = db[pos]
        has_target = valid.any(-1, keepdim=True)  # (H, A, 1)
        idx = torch.where(torch.isfinite(val) & has_target, idx, idx.new_tensor(-1))
        out[:, ac] = idx
        thr = (d_t + margin).unsqueeze(2)  # (H, A, 1, k)
        act = (val.unsqueeze(-1) < thr) & (idx >= 0).unsqueeze(-1)  # (H, A, K, k)
        n_active += int(act.sum())
        if previous is not None:  # a row's K new candidates against its K' previous ones
            was = (idx.unsqueeze(-1) == previous[:, ac].unsqueeze(2)).any(-1)  # (H, A, K)
            n_missed_prev += int((act.sum(-1) * ~was).sum())
        radius = d_t.amax(-1) + margin  # (H, A)
        n_overflow += int(((val[..., -1] < radius) & (idx[..., -1] >= 0)).sum())
    return ImpostorCandidates(
        index=out[0] if squeeze else out.contiguous(),
        n_active=n_active,
        n_missed=None,
        n_missed_previous=n_missed_prev if previous is not None else None,
        n_overflow=n_overflow,
    )
