"""Sequence costs: sums of frame distances along diagonals (Chen et al. 2016, Eq. 7).

``sequence_cost(dist, S)[q, p] = sum_{t<S} dist[q + t, p + t]`` is the cost of
matching the query window starting at frame q with the reference window starting
at frame p. It is computed in O(Q R log S), without prefix-sum differences, by
doubling: with S = a 2^k (a odd), the windows of a rows are summed first, then each
doubling adds two windows of L rows that follow one another on the diagonal,
``W_2L[q, p] = W_L[q, p] + W_L[q + L, p + L]``. Each doubling is one vectorised add
over the whole chunk, so S = 96 (a = 3) costs 2 + 5 passes over the rows. An odd a > 3
is summed by blocks: the query rows are cut into blocks of a rows, and along every
diagonal each block gets its suffix sums (from a row down to the block's last row)
and its prefix sums (from the block's first row down to a row); a window of a rows
starts in one block and ends in the next, so ``window = suffix(start) + prefix(start +
a - 1)``. No term is ever subtracted, so in float32 the absolute error of a window is
at most about ``(S - 1) * eps * sum_t |dist[q + t, p + t]|`` (a relative error below
S * eps for distances >= 0), whatever the route length, the chunking or the device.
Rows are processed in chunks of about ``chunk_rows`` output rows to bound memory.

:func:`sequence_cost_speeds` sums along lines of other slopes (SeqSLAM-style
velocities) for traverses driven at different speeds.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

DEFAULT_CHUNK_ROWS = 256


def _check_dist(dist: torch.Tensor, length: int) -> None:
    if not isinstance(dist, torch.Tensor) or dist.ndim < 2:
        got = tuple(dist.shape) if isinstance(dist, torch.Tensor) else type(dist).__name__
        raise ValueError(f"dist must be a (..., Q, R) tensor, got {got}")
    if not dist.is_floating_point():
        raise ValueError(f"dist must be floating point, got {dist.dtype}")
    if not isinstance(length, int) or length < 1:
        raise ValueError(f"length must be a positive int (frames), got {length!r}")
    q, r = dist.shape[-2:]
    if length > q or length > r:
        raise ValueError(
            f"length={length} frames is longer than the traverses: dist is (Q, R) = ({q}, {r})"
        )


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """Dtype in which sums of ``dtype`` distances are accumulated.

    Half precision (float16, bfloat16) cannot hold long sums: it is accumulated in
    float32 and the caller casts back; every other dtype is accumulated as it is.
    """
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def chunk_output_rows(chunk_rows: int, length: int) -> int:
    """Output rows per chunk: ``chunk_rows`` rounded down to a multiple of S (at least S).

    Chunks then start on block boundaries, so that no block is split.
    """
    return max(length, chunk_rows // length * length)


def block_rows(n_out: int, length: int) -> int:
    """Rows of the work buffer for ``n_out`` output rows: n_out + S - 1 rounded up to S."""
    return -(-(n_out + length - 1) // length) * length


def doubling_split(length: int) -> tuple[int, int]:
    """S = a * 2^k with a odd: the base windows of a rows, then k doublings.

    A doubling is one pass over the chunk whatever S, where summing a window by blocks
    costs 3 passes and about 2 S small operations (their overhead dominates at S = 96):
    S = 96 is summed as a = 3 and 5 doublings.
    """
    k = (length & -length).bit_length() - 1  # the power of two in S
    return length >> k, k


def sums_in_work(length: int) -> bool:
    """Whether :func:`window_sums_` leaves the sums of S rows in ``work`` (else in ``x``)."""
    base, doublings = doubling_split(length)
    return ((1 < base <= 3) + doublings) % 2 == 1


def _block_sums_(x: torch.Tensor, work: torch.Tensor, length: int, n_out: int) -> None:
    """Window sums of ``length`` rows by suffix + prefix sums within blocks, in place in x."""
    n_batch, _, width = x.shape
    p_out = width - length + 1
    nb = -(-(n_out + length - 1) // length)  # blocks holding the rows the windows cover
    nbo = -(-n_out // length)  # blocks holding output rows (suffixes needed)
    x4 = x[:, : nb * length].view(n_batch, nb, length, width)  # [N, n, W] -> [N, blocks, S, W]
    w4 = work[:, : nb * length].view(n_batch, nb, length, width)
    # Prefix sums down each diagonal within blocks 1.. (block 0's are never used).
    # Column 0 of rows j >= 1 only feeds entries that no window reads; keep it finite.
    w4[:, 1:, :, 0] = x4[:, 1:, :, 0]
    w4[:, 1:, 0] = x4[:, 1:, 0]
    for j in range(1, length):
        torch.add(x4[:, 1:, j, 1:], w4[:, 1:, j - 1, :-1], out=w4[:, 1:, j, 1:])
    # Suffix sums in place, bottom row of each block up (last column: never read).
    xs = x4[:, :nbo]
    for j in range(length - 2, -1, -1):
        xs[:, :, j, :-1] += xs[:, :, j + 1, 1:]
    # Window starting at row kS + j (j >= 1): suffix in block k + prefix of row j - 1
    # of block k + 1, S - 1 columns further right.
    nadd = min(nbo, nb - 1)
    x4[:, :nadd, 1:, :p_out] += w4[:, 1 : nadd + 1, : length - 1, length - 1 :]


def window_sums_(x: torch.Tensor, work: torch.Tensor, length: int, n_out: int) -> torch.Tensor:
    """Diagonal window sums of a chunk, in the two buffers.

    With S = a 2^k (:func:`doubling_split`), the windows of a rows are summed first
    (term by term for a <= 3, else by blocks), then each doubling adds two windows of
    L rows, L rows and columns apart: ``W_2L[q, p] = W_L[q, p] + W_L[q + L, p + L]``.
    Sums of sums, nothing subtracted; the doublings alternate between the buffers.

    Args:
        x: (N, n, W) frame distances of n = ``block_rows(n_out, S)`` consecutive query
            rows (rows past ``n_out + S - 1`` must be finite, e.g. 0); overwritten.
        work: (N, n, W) scratch of the same shape and dtype (any content); overwritten.
        length: S.
        n_out: output rows.

    Returns:
        (N, n_out, W) view of ``x`` or of ``work``, whose first W - S + 1 columns hold
        ``out[:, q, p] = sum_t x[:, q + t, p + t]`` (the other columns: scratch).
    """
    width = x.shape[2]
    base, doublings = doubling_split(length)
    rows = n_out + length - base  # windows of the base length that the doublings read
    src, dst = x, work
    if 1 < base <= 3:  # a - 1 passes term by term, no more than the blocks' 3
        cols = width - base + 1
        torch.add(x[:, :rows, :cols], x[:, 1 : rows + 1, 1 : cols + 1], out=work[:, :rows, :cols])
        for t in range(2, base):
            work[:, :rows, :cols] += x[:, t : t + rows, t : t + cols]
        src, dst = work, x
    elif base > 1:
        # every row a base block needs lies in x: ceil((rows + a - 1) / a) a <= n
        _block_sums_(x, work, base, rows)
    win = base
    for _ in range(doublings):
        rows -= win
        cols = width - 2 * win + 1
        torch.add(src[:, :rows, :cols], src[:, win : win + rows, win : win + cols], out=dst[:, :rows, :cols])
        src, dst = dst, src
        win *= 2
    return src[:, :n_out]


def sequence_cost(
    dist: torch.Tensor, length: int, *, chunk_rows: int = DEFAULT_CHUNK_ROWS
) -> torch.Tensor:
    """Sequence cost of every query window against every reference window (Eq. 7).

    Args:
        dist: (..., Q, R) frame distances (finite), e.g. (M, Q, R) for M heads.
        length: S, window length in frames (1 <= S <= min(Q, R)).
        chunk_rows: output rows per chunk (memory bound: two work buffers of about
            (chunk_rows + S) x R entries per head), rounded down to a multiple of S.

    Returns:
        (..., Q - S + 1, R - S + 1): ``out[..., q, p] = sum_{t<S} dist[..., q + t, p + t]``,
        dtype and device of ``dist`` (half precision is summed in float32).
    """
    _check_dist(dist, length)
    if not isinstance(chunk_rows, int) or chunk_rows < 1:
        raise ValueError(f"chunk_rows must be a positive int, got {chunk_rows!r}")
    *lead, q, r = dist.shape
    if length == 1:
        return dist.clone()
    acc = accumulation_dtype(dist.dtype)
    x = dist.reshape(-1, q, r)  # [..., Q, R] -> [N, Q, R]
    n_batch = x.shape[0]
    q_out, r_out = q - length + 1, r - length + 1
    out = dist.new_empty(n_batch, q_out, r_out)
    step = chunk_output_rows(chunk_rows, length)
    n_max = block_rows(min(step, q_out), length)
    buf = torch.empty(n_batch, n_max, r, dtype=acc, device=dist.device)
    work = torch.empty_like(buf)
    for q0 in range(0, q_out, step):
        b = min(step, q_out - q0)
        n = block_rows(b, length)
        have = b + length - 1  # real rows of this chunk
        u = buf[:, :n]
        u[:, :have] = x[:, q0 : q0 + have]
        u[:, have:] = 0
        out[:, q0 : q0 + b] = window_sums_(u, work[:, :n], length, b)[..., :r_out]
    return out.reshape(*lead, q_out, r_out)


def speed_offsets(speed: float, frames: torch.Tensor) -> torch.Tensor:
    """Reference offset of query frame i on the line of slope ``speed``: floor(v i + 1/2).

    Args:
        speed: v, reference frames per query frame (> 0).
        frames: (n,) long absolute query frame indices.

    Returns:
        (n,) long offsets.
    """
    return torch.floor(frames.to(torch.float64) * float(speed) + 0.5).long()


def sequence_cost_speeds(
    dist: torch.Tensor,
    length: int,
    speeds: Sequence[float],
    *,
    first_row: int = 0,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
) -> torch.Tensor:
    """Sequence costs along lines of several slopes (query and reference at other speeds).

    The window starting at query frame q and reference frame p visits, at window frame
    t, the reference frame ``p + g(q + t) - g(q)`` with ``g(i) = floor(v i + 1/2)``
    over absolute query indices i (``first_row`` is the absolute index of row 0). This
    differs from ``p + round(v t)`` by at most one frame and makes the lines shared
    between windows, so all windows are summed with one cumulative sum per speed:
    O(Q R V) whatever the length. For v = 1 it equals :func:`sequence_cost`.

    Args:
        dist: (..., Q, R) finite frame distances.
        length: S, window length in query frames.
        speeds: V slopes v > 0 (reference frames per query frame), e.g. 0.8 .. 1.25.
        first_row: absolute query index of row 0 (so chunked callers agree on g).
        chunk_rows: output rows per chunk.

    Returns:
        (..., V, Q - S + 1, R): cost of the line starting at (q, p); +inf where the line
        runs past the last reference frame.
    """
    _check_dist(dist, length)
    speeds = [float(v) for v in speeds]
    if not speeds or any(v <= 0 for v in speeds):
        raise ValueError(f"speeds must be a non-empty list of positive slopes, got {speeds}")
    *lead, q, r = dist.shape
    acc = accumulation_dtype(dist.dtype)
    x = dist.reshape(-1, q, r)  # [..., Q, R] -> [N, Q, R]
    n_batch = x.shape[0]
    q_out = q - length + 1
    out = dist.new_full((n_batch, len(speeds), q_out, r), float("inf"))
    dev = dist.device
    p = torch.arange(r, device=dev)
    for q0 in range(0, q_out, chunk_rows):
        b = min(chunk_rows, q_out - q0)
        n = b + length - 1
        rows = x[:, q0 : q0 + n].to(acc)  # [N, n, R]
        absolute = torch.arange(first_row + q0, first_row + q0 + n, device=dev)
        for vi, v in enumerate(speeds):
            h = speed_offsets(v, absolute)
            h = h - h[0]  # (n,) relative offsets, non-decreasing, h[0] = 0
            shift = int(h[b - 1])  # largest start offset among output rows
            wz = r + shift
            # z[:, i, j] = rows[:, i, j + h[i] - shift] (0 outside): lines -> columns.
            cols = torch.arange(wz, device=dev)[None, :] + (h[:, None] - shift)  # [n, Wz]
            inside = (cols >= 0) & (cols < r)
            z = torch.gather(rows, 2, cols.clamp(0, r - 1).expand(n_batch, n, wz))
            z = z * inside.to(acc)
            c = torch.cumsum(z, dim=1)  # [N, n, Wz]
            d = c[:, length - 1 :]
            if b > 1:
                d = torch.cat([d[:, :1], d[:, 1:] - c[:, : b - 1]], dim=1)  # [N, b, Wz]
            # out[:, q, p] = d[:, q, p - h[q] + shift]
            idx = p[None, :] - h[:b, None] + shift  # [b, R]
            seq = torch.gather(d, 2, idx.expand(n_batch, b, r))
            end = p[None, :] + (h[length - 1 : length - 1 + b] - h[:b])[:, None]  # [b, R]
            seq = seq.masked_fill(end >= r, float("inf"))
            out[:, vi, q0 : q0 + b] = seq.to(dist.dtype)
    return out.reshape(*lead, len(speeds), q_out, r)
