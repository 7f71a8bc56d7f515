"""Single-scale sequence recognition (Chen et al. 2016, Algorithm 1, Eq. 7-8).

For one scale of S frames with M offset heads: every query window of S frames is
compared with every reference window of S frames along the diagonal (Eq. 7) under
each head; the scale's hypothesis for that window is the reference start with the
lowest cost over all starts and heads (Eq. 8).

Query windows. Windows start at ``0, stride, 2 stride, ...`` (``stride`` = 1 gives
one hypothesis per query frame; ``stride`` = S gives the papers' consecutive
clusters). Each window has an anchor frame: its last frame (``anchor="end"``, an
online robot that has just seen it) or its middle frame ``S // 2`` (``"center"``).
Window k serves the ``stride`` query frames ending at its anchor (``"end"``) or
around it (``"center"``, ``stride // 2`` before), i.e. with stride 1 exactly its
anchor frame, with stride S all its frames. A served frame gets the reference frame
aligned with it inside the matched reference window. Frames no window serves (the
first S - 1 frames with ``"end"``, the ends with ``"center"``, a tail shorter than
a stride) get no answer: index -1, cost +inf (they count as missed).

Everything is computed in chunks of query windows: the distance rows a chunk needs
(chunk + S - 1 rows, all heads; one matrix product per head written straight into a
reused work buffer), their sequence costs (:func:`~mspr_torch.matching.sequence.
window_sums_`, in the two buffers, one head at a time while its rows are in
the cache) and argmins, then discarded, so a 10,000 x 10,000 route
with two dozen heads never holds all heads' full matrices at once. The argmin over
reference starts and heads never materialises a (Q, R) index map: the minimum of each
group of ``GROUP`` starts is taken per head and over heads (plain vectorised
minima), and only the best few groups are searched element by element (the k best
starts lie in the k groups with the lowest minima).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from mspr_torch.match import Match
from mspr_torch.matching.distances import (
    augment_query,
    augment_ref,
    pairwise_sq_dist,
    sliding_zscore,
    sq_dist_from_augmented,
    zscore_rows,
)
from mspr_torch.matching.sequence import (
    DEFAULT_CHUNK_ROWS,
    accumulation_dtype,
    block_rows,
    sequence_cost_speeds,
    sums_in_work,
    window_sums_,
)

ANCHORS = ("end", "center")
GROUP = 64  # reference starts per group in the two-stage argmin


class WorkBuffers:
    """Two work buffers reused across chunks and calls (grown on demand).

    Sequence sums of a chunk go through two (M, rows, width) buffers. A caller
    that asks for many chunks (multi-scale verification: every chunk of every scale)
    passes one instance to all of them; fresh buffers per chunk cost more in page
    faults than the sums themselves at a few thousand frames.
    """

    def __init__(self) -> None:
        self.buf: torch.Tensor | None = None
        self.work: torch.Tensor | None = None

    def get(
        self, n_batch: int, rows: int, width: int, dtype: torch.dtype, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b = self.buf
        if (
            b is None
            or b.shape[0] != n_batch
            or b.shape[1] < rows
            or b.shape[2] < width
            or b.dtype != dtype
            or b.device != device
        ):
            self.buf = torch.empty(n_batch, rows, width, dtype=dtype, device=device)
            self.work = torch.empty_like(self.buf)
        return self.buf[:, :rows, :width], self.work[:, :rows, :width]


@dataclass(frozen=True)
class ScaleEmbeddings:
    """One scale's query and reference embeddings under its M offset heads.

    Attributes:
        size: S, window length in frames.
        query: (M, Q, E) query embeddings (a (Q, E) tensor is taken as M = 1).
        ref: (M, R, E) reference embeddings.
    """

    size: int
    query: torch.Tensor
    ref: torch.Tensor

    def __post_init__(self) -> None:
        q, r = self.query, self.ref
        if isinstance(q, torch.Tensor) and q.ndim == 2:
            object.__setattr__(self, "query", q := q.unsqueeze(0))
        if isinstance(r, torch.Tensor) and r.ndim == 2:
            object.__setattr__(self, "ref", r := r.unsqueeze(0))
        if not (isinstance(q, torch.Tensor) and isinstance(r, torch.Tensor)) or q.ndim != 3 or r.ndim != 3:
            raise ValueError("ScaleEmbeddings: query and ref must be (M, Q, E) and (M, R, E) tensors")
        if q.shape[0] != r.shape[0] or q.shape[2] != r.shape[2]:
            raise ValueError(
                f"ScaleEmbeddings(size={self.size}): query (M, Q, E) = {tuple(q.shape)} and ref "
                f"(M, R, E) = {tuple(r.shape)} must share M and E"
            )
        if not isinstance(self.size, int) or not 1 <= self.size <= min(q.shape[1], r.shape[1]):
            raise ValueError(
                f"ScaleEmbeddings: size must be an int in 1..min(Q, R) = "
                f"{min(q.shape[1], r.shape[1])}, got {self.size!r}"
            )

    @property
    def n_query(self) -> int:
        return self.query.shape[1]

    @property
    def n_ref(self) -> int:
        return self.ref.shape[1]

    @property
    def n_heads(self) -> int:
        return self.query.shape[0]

    @property
    def device(self) -> torch.device:
        return self.query.device

    @property
    def dtype(self) -> torch.dtype:
        return self.query.dtype


@dataclass(frozen=True)
class ScaleDistances:
    """One scale's frame distances, already computed.

    Everything :class:`SequenceMatcher` and the verifiers do with a
    :class:`ScaleEmbeddings` they do with these rows, which must be the distances
    :meth:`SequenceMatcher.frame_distances` gives for the scale's embeddings. The
    streaming localiser holds its recent rows so; speed hypotheses share one matrix
    of every query frame, each showing its own sequence of rows (``frames``).

    Attributes:
        size: S, window length in frames.
        dist: (M, N, R) distances of N query frames to every reference frame per head.
        frames: optional (Q,) long, the row of ``dist`` at each of the Q query steps
            (a query resampled under a speed hypothesis: rows repeated or skipped);
            None: the N rows as they are (Q = N).
    """

    size: int
    dist: torch.Tensor
    frames: torch.Tensor | None = None

    def __post_init__(self) -> None:
        d = self.dist
        if not isinstance(d, torch.Tensor) or d.ndim != 3:
            raise ValueError("ScaleDistances: dist must be an (M, Q, R) tensor")
        f = self.frames
        if f is not None:
            if not isinstance(f, torch.Tensor) or f.ndim != 1 or f.dtype != torch.long:
                raise ValueError("ScaleDistances: frames must be a (Q,) long tensor")
            if f.numel() and (int(f.min()) < 0 or int(f.max()) >= d.shape[1]):
                raise ValueError(f"ScaleDistances: frames must index the {d.shape[1]} rows of dist")
        if not isinstance(self.size, int) or not 1 <= self.size <= min(self.n_query, d.shape[2]):
            raise ValueError(
                f"ScaleDistances: size must be an int in 1..min(Q, R) = {min(self.n_query, d.shape[2])}, "
                f"got {self.size!r}"
            )

    def rows(self, rows: torch.Tensor | slice) -> torch.Tensor:
        """(M, n, R) the distances of the selected query steps."""
        if self.frames is None:
            return self.dist[:, rows]
        return self.dist[:, self.frames[rows].to(self.dist.device)]

    def copy_rows(self, lo: int, hi: int, out: torch.Tensor, head: int | None = None) -> None:
        """Write the distances of query steps lo .. hi - 1 into ``out``, any strides.

        Args:
            lo, hi: query steps. out: (M, hi - lo, R), or (1, hi - lo, R) for one head.
            head: the one head to copy, or None for all M.
        """
        dist = self.dist if head is None else self.dist[head : head + 1]
        if self.frames is None:
            out.copy_(dist[:, lo:hi])
            return
        idx = self.frames[lo:hi].to(dist.device)
        if out.dtype != dist.dtype:
            out.copy_(dist[:, idx])
            return
        for h in range(dist.shape[0]):  # straight into the (strided) buffer, no temporary
            torch.index_select(dist[h], 0, idx, out=out[h])

    @property
    def n_query(self) -> int:
        return self.dist.shape[1] if self.frames is None else self.frames.numel()

    @property
    def n_ref(self) -> int:
        return self.dist.shape[2]

    @property
    def n_heads(self) -> int:
        return self.dist.shape[0]

    @property
    def device(self) -> torch.device:
        return self.dist.device

    @property
    def dtype(self) -> torch.dtype:
        return self.dist.dtype


@dataclass(frozen=True)
class ScaleWindowSums:
    """The sequence sums of one scale's last query window, already computed.

    The streaming localiser under speed search keeps each hypothesis's window sums up to
    date step by step (one row in, one row out) rather than summing the window's S rows
    again each frame. Only the window ending at the last of the ``n_query`` steps can be
    verified with them (``CoarseToFine(..., last_window_only=True)``).

    Attributes:
        size: S, window length.
        sums: (M, P) per head ``sum_t d[n - S + t, p + t]``, P = R - S + 1 reference starts.
        n_query: n steps of the query so far (the window covers steps n - S .. n - 1).
        dtype: the dtype of the costs returned (``sums`` may hold a wider one).
    """

    size: int
    sums: torch.Tensor
    n_query: int
    dtype: torch.dtype

    def __post_init__(self) -> None:
        if not isinstance(self.sums, torch.Tensor) or self.sums.ndim != 2:
            raise ValueError("ScaleWindowSums: sums must be an (M, P) tensor")
        if not isinstance(self.size, int) or not 1 <= self.size <= self.n_query:
            raise ValueError(f"ScaleWindowSums: size must be an int in 1..{self.n_query}, got {self.size!r}")

    @property
    def n_ref(self) -> int:
        return self.sums.shape[1] + self.size - 1

    @property
    def n_heads(self) -> int:
        return self.sums.shape[0]

    @property
    def device(self) -> torch.device:
        return self.sums.device


@dataclass(frozen=True)
class ScaleMatch:
    """Hypotheses of one scale: per query window and per query frame.

    Attributes:
        size: S frames.
        match: per query frame (Q,): aligned reference frame and its window's cost (None
            where the verifier was asked not to build it, ``CoarseToFine(scale_frames=False)``).
        window_start: (K,) long, query start frame of each window.
        ref_start: (K,) long, best reference start frame (-1 where no hypothesis).
        cost: (K,) window cost at ``ref_start`` (+inf where no hypothesis).
        head: (K,) long, offset head with the lowest cost.
        speed: (K,) float, slope of the matched line (1.0 without speed search).
    """

    size: int
    match: Match | None
    window_start: torch.Tensor
    ref_start: torch.Tensor
    cost: torch.Tensor
    head: torch.Tensor
    speed: torch.Tensor


def anchor_offset(size: int, anchor: str) -> int:
    """Position of the anchor frame inside a window of ``size`` frames."""
    if anchor == "end":
        return size - 1
    if anchor == "center":
        return size // 2
    raise ValueError(f"anchor must be one of {ANCHORS}, got {anchor!r}")


def _check_stride(stride: int, size: int) -> None:
    if not isinstance(stride, int) or not 1 <= stride <= size:
        raise ValueError(
            f"stride must be an int in 1..S (S = {size} frames, the window length), got {stride!r}"
        )


def served_frames(
    window_start: torch.Tensor, size: int, stride: int, anchor: str, n_query: int
) -> torch.Tensor:
    """Which window answers each query frame.

    Args:
        window_start: (K,) long window start frames.
        size: S. stride: step between windows (1..S). anchor: "end" or "center".
        n_query: Q.

    Returns:
        (Q,) long window index per query frame, -1 for frames no window serves.
    """
    _check_stride(stride, size)
    anchor_at = window_start + anchor_offset(size, anchor)  # (K,)
    before = stride - 1 if anchor == "end" else stride // 2
    owner = torch.full((n_query,), -1, dtype=torch.long, device=window_start.device)
    k = torch.arange(window_start.numel(), device=window_start.device)
    for j in range(stride):  # stride <= S, a few steps
        frame = anchor_at - before + j
        owner[frame] = k
    return owner


def diagonal_sums(rows: torch.Tensor) -> torch.Tensor:
    """The cost of one query window of S rows against every reference start.

    Args:
        rows: (M, S, R) the window's distance rows.

    Returns:
        (M, R - S + 1) ``out[m, p] = sum_t rows[m, t, p + t]`` (a new tensor).
    """
    m, size, r = rows.shape
    sm, st, sr = rows.stride()  # any strides: a slice of a larger buffer is read in place
    diag = rows.as_strided((m, size, r - size + 1), (sm, st + sr, sr))  # [M, S, P]: row t shifted by t
    return diag.sum(1)


def _best_over_heads(seq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(M, k, P) costs -> best over heads (k, P) and the first head reaching it (k, P) long."""
    cost = seq[0].clone()
    for h in range(1, seq.shape[0]):
        torch.minimum(cost, seq[h], out=cost)
    choice = torch.zeros(cost.shape, dtype=torch.long, device=cost.device)
    if seq.shape[0] > 1:
        for h in range(seq.shape[0] - 1, -1, -1):  # lowest head written last wins ties
            choice.masked_fill_(seq[h] == cost, h)
    return cost, choice


def _smallest_starts(
    grouped: torch.Tensor, seq: torch.Tensor, top: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``top`` lowest costs over reference starts and heads, per query window.

    Args:
        grouped: (M, k, g, G) view of the costs, starts past P padded with +inf.
        seq: (M, k, P) the same costs.
        top: K <= P.

    Returns:
        vals (k, K) ascending, start (k, K) long, head (k,) long of the best start.
    """
    n_heads, k, n_groups, size = grouped.shape
    gmin = grouped.amin(-1).amin(0)  # [M, k, g] -> [k, g] best per group over heads
    kk = min(top, n_groups)
    if kk == 1:
        grp = gmin.argmin(1, keepdim=True)  # [k, 1]
    else:
        grp = torch.topk(gmin, kk, dim=1, largest=False).indices.sort(dim=1).values  # [k, kk]
    cand = grouped.gather(2, grp[None, :, :, None].expand(n_heads, k, kk, size))  # [M, k, kk, G]
    cand = cand.amin(0).reshape(k, kk * size)  # [k, kk*G] best over heads
    if top == 1:
        vals, pos = cand.min(1, keepdim=True)  # first (lowest) start on ties
    else:
        vals, pos = torch.topk(cand, top, dim=1, largest=False)  # [k, K] ascending
    start = grp.gather(1, pos // size) * size + pos % size  # [k, K]
    at = seq.gather(2, start[None, :, :1].expand(n_heads, k, 1))  # [M, k, 1]
    head = at.squeeze(2).argmin(0)  # [k]
    return vals, start, head


class SequenceMatcher(nn.Module):
    """Sequence matching at one scale (Algorithm 1): best reference start per query window.

    Args:
        stride: step between query windows in frames (1 = every frame, S = consecutive).
        anchor: "end" (window ends at the current frame) or "center".
        zscore_rows: z-score each query frame's distances over all references before
            summing (normalises appearance change between traverses).
        local_contrast_window: window in reference frames of the local contrast
            (:func:`~mspr_torch.matching.distances.sliding_zscore`), or None.
        speeds: slopes v of the matched lines (reference frames per query frame), e.g.
            [0.8, 0.9, 1.0, 1.1, 1.25]; None = equal speed (v = 1 only).
        chunk_rows: query rows per chunk (memory bound: a chunk holds two work buffers of
            about M x (chunk_rows + S) x R distances; at 256, 4 heads and 3,576 reference
            frames they stay near a 32 MB last-level cache: 1.2-1.3x faster than 512 on
            2 CPU cores; the costs round differently, the demo run's metrics stay as pinned).
        top_k: reference frames kept in ``Match.ranked`` per query frame.
    """

    def __init__(
        self,
        *,
        stride: int = 1,
        anchor: str = "end",
        zscore_rows: bool = False,
        local_contrast_window: int | None = None,
        speeds: Sequence[float] | None = None,
        chunk_rows: int = DEFAULT_CHUNK_ROWS,
        top_k: int = 1,
    ) -> None:
        super().__init__()
        anchor_offset(1, anchor)  # validates the name
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be a positive int, got {stride!r}")
        if local_contrast_window is not None and local_contrast_window < 2:
            raise ValueError(
                f"local_contrast_window must be None or >= 2 frames, got {local_contrast_window}"
            )
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be >= 1, got {chunk_rows}")
        if top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {top_k}")
        if speeds is not None:
            speeds = [float(v) for v in speeds]
            if not speeds or any(v <= 0 for v in speeds):
                raise ValueError(f"speeds must be None or positive slopes, got {speeds}")
            if speeds == [1.0]:
                speeds = None
        self.stride = stride
        self.anchor = anchor
        self.zscore_rows = bool(zscore_rows)
        self.local_contrast_window = local_contrast_window
        self.speeds = speeds
        self.chunk_rows = int(chunk_rows)
        self.top_k = int(top_k)

    def equal_speed(self) -> SequenceMatcher:
        """This matcher without speed search (every other setting kept), for multi-scale use."""
        if self.speeds is None:
            return self
        clone = copy.copy(self)  # a shallow copy keeps every setting, present and future
        clone.speeds = None
        return clone

    # ------------------------------------------------------------------ engine
    def window_starts(self, size: int, n_query: int, device: torch.device | None = None) -> torch.Tensor:
        """(K,) long start frames of the query windows of ``size`` frames."""
        _check_stride(self.stride, size)
        return torch.arange(0, n_query - size + 1, self.stride, device=device)

    def distance_rows(self, scale: ScaleEmbeddings | ScaleDistances, rows: torch.Tensor | slice) -> torch.Tensor:
        """(M, n, R) normalised squared distances of the selected query frames to all references."""
        if isinstance(scale, ScaleDistances):
            return scale.rows(rows)
        return self._normalise(pairwise_sq_dist(scale.query[:, rows], scale.ref))

    def _normalise(self, dist: torch.Tensor) -> torch.Tensor:
        """(M, n, R) squared distances -> the normalised distances (per query row)."""
        if self.local_contrast_window is not None:
            dist = sliding_zscore(dist, self.local_contrast_window)
        if self.zscore_rows:
            dist = zscore_rows(dist, statistics="torch")
        return dist

    def _plain_distances(self) -> bool:
        return self.local_contrast_window is None and not self.zscore_rows

    def _chunk_sums(
        self,
        scale: ScaleEmbeddings,
        w0: int,
        n_out: int,
        ws: WorkBuffers,
        ref_aug: torch.Tensor | None,
        width: int,
        normalise: bool = False,
    ) -> torch.Tensor:
        """Equal-speed sequence costs of the windows starting at w0 .. w0 + n_out - 1.

        Args:
            scale: the scale's embeddings. w0: first window start. n_out: windows.
            ws: work buffers. ref_aug: (M, R, E + 2) augmented references (plain
                distances) or None (normalised distances via :meth:`distance_rows`).
            width: buffer row length >= R (room for padding after the P starts).
            normalise: z-score each window's costs over its P starts (:func:`zscore_rows`),
                head by head while its sums are in the cache.

        Returns:
            (M, n_out, width) view of one of ``ws``'s buffers: the costs in its first
            P = R - S + 1 columns, scratch after them.
        """
        size, n_r = scale.size, scale.n_ref
        have = n_out + size - 1  # query rows the windows cover
        n = block_rows(n_out, size)
        acc = accumulation_dtype(scale.dtype)
        buf, work = ws.get(scale.n_heads, n, width, acc, scale.device)
        u = buf[:, :, :n_r]  # [M, n, R], row stride = width
        w = work[:, :, :n_r]
        given = isinstance(scale, ScaleDistances)
        if not given:
            u[:, :have] = self.frame_distances(scale, scale.query[:, w0 : w0 + have], ref_aug)
        u[:, have:] = 0
        for h in range(scale.n_heads):  # one head's rows at a time stay in the cache
            if given:
                scale.copy_rows(w0, w0 + have, u[h : h + 1, :have], head=h)
            sums = window_sums_(u[h : h + 1], w[h : h + 1], size, n_out)
            if normalise:
                costs = sums[:, :, : n_r - size + 1]
                zscore_rows(costs, out=costs)
        return (work if sums_in_work(size) else buf)[:, :n_out]

    def frame_distances(
        self, scale: ScaleEmbeddings, query: torch.Tensor, ref_aug: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The distances that sequence sums add up, of some query embeddings.

        Args:
            scale: the scale (its references). query: (M, n, E) query embeddings.
            ref_aug: :meth:`reference_terms` of the scale (computed when None).

        Returns:
            (M, n, R) distances in the accumulation dtype (:func:`accumulation_dtype`).
        """
        acc = accumulation_dtype(scale.dtype)
        if not self._plain_distances():
            return self._normalise(pairwise_sq_dist(query, scale.ref)).to(acc)
        ref_aug = self.reference_terms(scale) if ref_aug is None else ref_aug
        return sq_dist_from_augmented(augment_query(query.to(acc)), ref_aug)  # [M, n, R]

    def reference_terms(self, scale: ScaleEmbeddings) -> torch.Tensor:
        """(M, R, E + 2) the scale's references augmented for one matrix product per head."""
        return augment_ref(scale.ref.to(accumulation_dtype(scale.ref.dtype)))

    def _ref_aug(self, scale: ScaleEmbeddings | ScaleDistances) -> torch.Tensor | None:
        if not self._plain_distances() or isinstance(scale, ScaleDistances):
            return None
        return self.reference_terms(scale)  # [M, R, E+2]

    def window_costs(
        self,
        scale: ScaleEmbeddings,
        starts: torch.Tensor,
        *,
        normalise_windows: bool = False,
        buffers: WorkBuffers | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Costs of the given query windows against every reference start, best over heads.

        Args:
            scale: the scale's embeddings.
            starts: (k,) long sorted query window start frames (a chunk).
            normalise_windows: z-score each head's cost row over reference starts before
                taking the best head (makes costs comparable across scales).
            buffers: work buffers to reuse (equal speed); None: fresh ones.

        Returns:
            cost: (k, P) best cost over heads (and speeds), P = R - S + 1 without speeds,
                R with speeds (+inf where a line leaves the reference).
            choice: (k, P) long, ``head * V + speed_index`` of the best (the lowest on ties).
        """
        seq, cast = self._window_seq(scale, starts, normalise_windows, buffers)
        cost, choice = _best_over_heads(seq)
        return cost.to(cast), choice

    def window_best(
        self,
        scale: ScaleEmbeddings | ScaleDistances,
        starts: torch.Tensor,
        *,
        normalise_windows: bool = False,
        buffers: WorkBuffers | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """As :meth:`window_costs`, with each window's best start, and its head only there.

        Multi-scale verification needs the whole cost rows but the head only at each
        row's best start, so the (k, P) map of heads is never built. ``buffers`` as in
        :meth:`window_costs`; every tensor returned is new (none is a view of them).

        Returns:
            cost: (k, P) best cost over heads (and speeds), as :meth:`window_costs`.
            best: (k,) each row's lowest cost. arg: (k,) long its start (the first on ties).
            head: (k,) long ``head * V + speed_index`` reaching it there (the lowest on ties).
        """
        seq, cast = self._window_seq(scale, starts, normalise_windows, buffers)
        cost = seq[0].clone()
        for h in range(1, seq.shape[0]):
            torch.minimum(cost, seq[h], out=cost)
        cost = cost.to(cast)
        best, arg = cost.min(dim=1)
        at_best = seq.gather(2, arg.to(seq.device)[None, :, None].expand(seq.shape[0], -1, 1)).squeeze(2)  # [M', k]
        head = (at_best.to(cast) == best[None]).to(torch.uint8).argmax(0)  # the first head reaching the best
        return cost, best, arg, head

    def _window_seq(
        self,
        scale: ScaleEmbeddings | ScaleDistances | ScaleWindowSums,
        starts: torch.Tensor,
        normalise_windows: bool,
        buffers: WorkBuffers | None = None,
    ) -> tuple[torch.Tensor, torch.dtype]:
        """(M', k, P) costs of the windows under every head (and speed), and the dtype to return."""
        size = scale.size
        w0, w1 = int(starts[0]), int(starts[-1])
        rows = starts - w0
        every = rows.numel() == w1 - w0 + 1  # stride 1: all rows, no selection copy
        if self.speeds is not None:
            # Lines are defined on absolute query frames: use contiguous rows.
            dist = self.distance_rows(scale, slice(w0, w1 + size))  # [M, n, R]
            seq = sequence_cost_speeds(
                dist, size, self.speeds, first_row=w0, chunk_rows=max(w1 - w0 + 1, 1)
            )  # [M, V, n - S + 1, R]
            seq = seq.flatten(0, 1)  # [M*V, n - S + 1, R]
            del dist
            if not every:
                seq = seq[:, rows]  # [M*V, k, P]
            if normalise_windows:  # lines that leave the reference are +inf
                seq = zscore_rows(seq, ignore_inf=True, out=seq)
            return seq, seq.dtype
        if isinstance(scale, ScaleWindowSums):
            if starts.numel() != 1 or w0 != scale.n_query - size:
                raise ValueError(f"ScaleWindowSums hold the window starting at step {scale.n_query - size} "
                                 f"only, not those starting at {starts.tolist()}")
            seq = scale.sums.to(accumulation_dtype(scale.dtype), copy=True)[:, None]  # [M, 1, P]
            if normalise_windows:
                seq = zscore_rows(seq, out=seq)
            return seq, scale.dtype
        if isinstance(scale, ScaleDistances) and starts.numel() == 1:
            # One window of given rows (the streaming localiser's current frame): its
            # diagonals read in place, no copy into work buffers.
            seq = diagonal_sums(scale.rows(slice(w0, w0 + size)).to(accumulation_dtype(scale.dtype)))[:, None]
            if normalise_windows:
                seq = zscore_rows(seq, out=seq)
            return seq, scale.dtype
        # Windows of a chunk span (k - 1) stride + S <= k S rows (stride <= S), so
        # contiguous rows are never more work than per-window blocks.
        seq = self._chunk_sums(
            scale, w0, w1 - w0 + 1, WorkBuffers() if buffers is None else buffers,
            self._ref_aug(scale), scale.n_ref, normalise=normalise_windows and every,
        )[:, :, : scale.n_ref - size + 1]  # [M, n - S + 1, P], a view of a work buffer (the caller's until its next call)
        if not every:
            seq = seq[:, rows]  # [M, k, P]
            if normalise_windows:
                seq = zscore_rows(seq, out=seq)
        return seq, scale.dtype

    def windows_per_chunk(self) -> int:
        """Query windows per chunk, so that a chunk spans about ``chunk_rows`` query rows."""
        return max(1, self.chunk_rows // self.stride)

    def _speed_values(self, device: torch.device) -> torch.Tensor:
        return torch.tensor(self.speeds or [1.0], dtype=torch.float64, device=device)

    def aligned_frames(
        self,
        window_start: torch.Tensor,
        ref_start: torch.Tensor,
        speed: torch.Tensor,
        frames: torch.Tensor,
        n_ref: int,
    ) -> torch.Tensor:
        """Reference frame aligned with query frame ``frames`` inside the matched window.

        Args:
            window_start, ref_start: (n,) long. speed: (n,) float slopes.
            frames: (n,) long query frames inside their windows.
            n_ref: R (answers are clipped to 0..R-1).

        Returns:
            (n,) long reference frames (-1 where ref_start is -1).
        """
        off = torch.floor(frames.double() * speed + 0.5) - torch.floor(window_start.double() * speed + 0.5)
        out = (ref_start + off.long()).clamp(0, n_ref - 1)
        return torch.where(ref_start >= 0, out, ref_start)

    # ----------------------------------------------------------------- forward
    def forward(self, scale: ScaleEmbeddings) -> ScaleMatch:
        """Single-scale recognition.

        Args:
            scale: ScaleEmbeddings (query (M, Q, E), ref (M, R, E), size S).

        Returns:
            ScaleMatch with per-window hypotheses and the per-frame Match.
        """
        size, n_q, n_r = scale.size, scale.n_query, scale.n_ref
        dev = scale.device
        starts = self.window_starts(size, n_q, dev)
        n_win = starts.numel()
        n_speed = len(self.speeds or [1.0])
        speeds = self._speed_values(dev)
        top = min(self.top_k, n_r - size + 1)
        ref_start = torch.full((n_win,), -1, dtype=torch.long, device=dev)
        cost = torch.full((n_win,), float("inf"), dtype=scale.dtype, device=dev)
        choice = torch.zeros(n_win, dtype=torch.long, device=dev)
        ranked_start = torch.full((n_win, top), -1, dtype=torch.long, device=dev)
        if self.speeds is None:
            self._forward_equal_speed(scale, starts, top, ref_start, cost, choice, ranked_start)
        else:
            per_chunk = self.windows_per_chunk()
            for c0 in range(0, n_win, per_chunk):
                st = starts[c0 : c0 + per_chunk]
                wc, ch = self.window_costs(scale, st)  # [k, P]
                vals, idx = torch.topk(wc, top, dim=1, largest=False)  # [k, top]
                ok = torch.isfinite(vals)
                ranked_start[c0 : c0 + st.numel()] = torch.where(ok, idx, -1)
                ref_start[c0 : c0 + st.numel()] = torch.where(ok[:, 0], idx[:, 0], -1)
                cost[c0 : c0 + st.numel()] = vals[:, 0]
                choice[c0 : c0 + st.numel()] = ch.gather(1, idx[:, :1]).squeeze(1)
        head, speed_i = choice // n_speed, choice % n_speed
        window_speed = speeds[speed_i]
        match = self.frame_match(
            starts, ref_start, cost, window_speed, size, n_q, n_r, ranked_start=ranked_start
        )
        return ScaleMatch(size, match, starts, ref_start, cost, head, window_speed.to(scale.dtype))

    def _forward_equal_speed(
        self,
        scale: ScaleEmbeddings,
        starts: torch.Tensor,
        top: int,
        ref_start: torch.Tensor,
        cost: torch.Tensor,
        choice: torch.Tensor,
        ranked_start: torch.Tensor,
    ) -> None:
        """Fills the per-window results of :meth:`forward` (equal speed), chunk by chunk."""
        size, n_r = scale.size, scale.n_ref
        n_p = n_r - size + 1
        n_groups = -(-n_p // GROUP)
        width = max(n_r, n_groups * GROUP)  # room for +inf padding after the P starts
        ws = WorkBuffers()
        ref_aug = self._ref_aug(scale)
        per_chunk = self.windows_per_chunk()
        n_win = starts.numel()
        for c0 in range(0, n_win, per_chunk):
            k = min(per_chunk, n_win - c0)
            w0 = c0 * self.stride  # starts are 0, stride, 2 stride, ...
            n_out = (k - 1) * self.stride + 1
            rows = self._chunk_sums(scale, w0, n_out, ws, ref_aug, width)[:, :: self.stride]  # [M, k, width]
            rows[:, :, n_p : n_groups * GROUP] = float("inf")
            grouped = rows[:, :, : n_groups * GROUP].unflatten(2, (n_groups, GROUP))  # [M,k,g,G]
            vals, idx, head = _smallest_starts(grouped, rows[:, :, :n_p], top)
            ok = torch.isfinite(vals)
            sl = slice(c0, c0 + k)
            ranked_start[sl] = torch.where(ok, idx, -1)
            ref_start[sl] = torch.where(ok[:, 0], idx[:, 0], -1)
            cost[sl] = vals[:, 0].to(cost.dtype)
            choice[sl] = head

    def frame_match(
        self,
        window_start: torch.Tensor,
        ref_start: torch.Tensor,
        cost: torch.Tensor,
        speed: torch.Tensor,
        size: int,
        n_query: int,
        n_ref: int,
        *,
        ranked_start: torch.Tensor | None = None,
    ) -> Match:
        """Per-window hypotheses -> per-query-frame Match (aligned frames, window cost).

        Args:
            window_start, ref_start: (K,) long. cost: (K,). speed: (K,) float64 slopes.
            size: S. n_query: Q. n_ref: R.
            ranked_start: optional (K, top) long reference starts in rank order (-1 padded).

        Returns:
            Match over Q query frames (-1 / +inf for frames no window serves).
        """
        dev = window_start.device
        owner = served_frames(window_start, size, self.stride, self.anchor, n_query)  # (Q,)
        served = owner >= 0
        frames = torch.arange(n_query, device=dev)
        k = owner.clamp(min=0)
        index = self.aligned_frames(window_start[k], ref_start[k], speed[k].double(), frames, n_ref)
        index = torch.where(served, index, -1)
        frame_cost = torch.where(served, cost[k], torch.full_like(cost[k], float("inf")))
        index = torch.where(torch.isfinite(frame_cost), index, -1)
        ranked = None
        if ranked_start is not None:
            top = ranked_start.shape[1]
            rk = ranked_start[k]  # [Q, top]
            ranked = self.aligned_frames(
                window_start[k, None].expand(-1, top).reshape(-1),
                rk.reshape(-1),
                speed[k, None].double().expand(-1, top).reshape(-1),
                frames[:, None].expand(-1, top).reshape(-1),
                n_ref,
            ).reshape(n_query, top)
            ranked = torch.where(served[:, None], ranked, -1)
        frame_speed = torch.where(index >= 0, speed[k].double(), torch.full_like(speed[k].double(), float("nan")))
        return Match(index, frame_cost, ranked, frame_speed)
