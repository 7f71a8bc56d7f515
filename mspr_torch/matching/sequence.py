"""Sequence costs: sums of frame distances along diagonals (Chen et al. 2016, Eq. 7).

``sequence_cost(dist, S)[q, p] = sum_{t<S} dist[q + t, p + t]`` is the cost of
matching the query window starting at frame q with the reference window starting
at frame p. It is computed in O(Q R) whatever S from prefix sums along the
diagonals, differenced S rows apart: on CPU by one vectorised in-place add per row
(``c[i, j] = x[i, j] + c[i-1, j-1]``), on other devices by shearing the matrix so
that diagonals become columns and calling ``cumsum`` (few kernel launches). Rows are processed in chunks of ``chunk_rows`` output rows, which
(i) bounds memory and (ii) bounds the float32 rounding of the cumulative sums:
a prefix never runs over more than ``chunk_rows + S - 1`` frames, and it sums
``dist - mean(chunk)`` (the mean is added back as ``S * mean``), so the absolute
error stays below about ``(chunk_rows + S) * eps * max|dist - mean|`` plus the
rounding of ``S * mean`` on any route length (a single prefix over a 10,000-frame
route would lose orders of magnitude more).

:func:`sequence_cost_speeds` sums along lines of other slopes (SeqSLAM-style
velocities) for traverses driven at different speeds.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

DEFAULT_CHUNK_ROWS = 512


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


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    # Half precision cannot hold prefix sums; accumulate in float32 and cast back.
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _diagonal_window_sums_rows(x: torch.Tensor, length: int) -> torch.Tensor:
    """Same as :func:`_diagonal_window_sums`, by in-place diagonal prefix sums row by row.

    ``c[i, j] = x[i, j] + c[i - 1, j - 1]`` as one vectorised add per row (on CPU this
    streams each row once and beats the sheared ``cumsum``); overwrites ``x``.
    """
    n = x.shape[1]
    b = n - length + 1
    r_out = x.shape[2] - length + 1
    for i in range(1, n):
        x[:, i, 1:] += x[:, i - 1, :-1]
    out = x[:, length - 1 :, length - 1 : length - 1 + r_out].clone()  # [N, b, R-S+1]
    if b > 1 and r_out > 1:
        out[:, 1:, 1:] -= x[:, : b - 1, : r_out - 1]
    return out


def _diagonal_window_sums(x: torch.Tensor, length: int) -> torch.Tensor:
    """Window sums along diagonals for one chunk.

    Args:
        x: (N, n, R) distance rows, n = b + length - 1.
        length: S.

    Returns:
        (N, b, R - S + 1): out[:, q, p] = sum_t x[:, q + t, p + t].
    """
    n_batch, n, r = x.shape
    b = n - length + 1
    r_out = r - length + 1
    xp = F.pad(x, (b - 1, b)).contiguous()  # [N, n, R] -> [N, n, Wp], Wp = R + 2b - 1
    wp = r + 2 * b - 1
    wz = r - length + b
    # Shear: z[:, i, j] = xp[:, i, i + j] = x[:, i, i + j - (b - 1)]; diagonals -> columns.
    z = xp.as_strided((n_batch, n, wz), (n * wp, wp + 1, 1), xp.storage_offset())
    c = torch.cumsum(z, dim=1)  # [N, n, Wz] prefix sums down each diagonal
    d = c[:, length - 1 :]  # [N, b, Wz] sum of rows 0..q+S-1
    if b > 1:
        d = torch.cat([d[:, :1], d[:, 1:] - c[:, : b - 1]], dim=1)  # minus rows 0..q-1
    d = d.contiguous()
    # Unshear: out[:, q, p] = d[:, q, p - q + b - 1].
    return d.as_strided((n_batch, b, r_out), (b * wz, wz - 1, 1), d.storage_offset() + b - 1)


def sequence_cost(
    dist: torch.Tensor, length: int, *, chunk_rows: int = DEFAULT_CHUNK_ROWS
) -> torch.Tensor:
    """Sequence cost of every query window against every reference window (Eq. 7).

    Args:
        dist: (..., Q, R) frame distances (finite), e.g. (M, Q, R) for M heads.
        length: S, window length in frames (1 <= S <= min(Q, R)).
        chunk_rows: output rows per chunk (memory and float32 error bound).

    Returns:
        (..., Q - S + 1, R - S + 1): ``out[..., q, p] = sum_{t<S} dist[..., q + t, p + t]``,
        dtype and device of ``dist``.
    """
    _check_dist(dist, length)
    if chunk_rows < 1:
        raise ValueError(f"chunk_rows must be >= 1, got {chunk_rows}")
    *lead, q, r = dist.shape
    if length == 1:
        return dist.clone()
    acc = _acc_dtype(dist.dtype)
    x = dist.reshape(-1, q, r)  # [..., Q, R] -> [N, Q, R]
    q_out, r_out = q - length + 1, r - length + 1
    out = dist.new_empty(x.shape[0], q_out, r_out)
    for q0 in range(0, q_out, chunk_rows):
        b = min(chunk_rows, q_out - q0)
        rows = x[:, q0 : q0 + b + length - 1].to(acc)
        # Prefix sums of (d - mean) stay small: rounding no longer grows with the offset.
        mu = rows.mean(dim=(1, 2), keepdim=True)  # [N, 1, 1]
        rows = rows - mu  # a fresh tensor, overwritten by the in-place prefix sums
        if dist.device.type == "cpu":
            sums = _diagonal_window_sums_rows(rows, length)
        else:
            sums = _diagonal_window_sums(rows, length)
        out[:, q0 : q0 + b] = (sums + length * mu).to(dist.dtype)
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
    acc = _acc_dtype(dist.dtype)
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
