"""Segments of a traverse at one scale, query windows, and the map to the finest scale.

Chen et al. (ICRA 2014) cut the reference traverse into consecutive segments of S_k
frames (or metres) at each scale k; one SVM learns each segment. Here segments are cut
in the sequence index space of :class:`~mspr_torch.methods.MethodInputs` (frames, or
distance steps when both traverses are resampled by distance), so a length in metres
is a number of steps. Segment j covers index units ``[j * S, (j + 1) * S)``; a trailing
remainder shorter than half a segment joins the last full segment (so no segment is
too short to train), a longer one is a segment of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True, eq=False)
class Segments:
    """The segments of one traverse at one scale.

    Attributes:
        name: the scale's name in messages and keys, e.g. ``"s10"``.
        size: S, nominal segment length in index units.
        starts: (n,) long, first index of each segment.
        ends: (n,) long, one past the last index of each segment.
        labels: (N,) long, segment of every index, non-decreasing.
    """

    name: str
    size: int
    starts: torch.Tensor
    ends: torch.Tensor
    labels: torch.Tensor

    @property
    def n_segments(self) -> int:
        return int(self.starts.numel())

    @property
    def lengths(self) -> torch.Tensor:
        """(n,) long, index units per segment."""
        return self.ends - self.starts


def cut_segments(n_units: int, size: int, name: str | None = None) -> Segments:
    """Consecutive segments of ``size`` units over ``n_units`` units.

    Args:
        n_units: N, length of the traverse in index units (frames or distance steps).
        size: S >= 1, segment length.
        name: the scale's name (default ``f"s{size}"``).

    Returns:
        The Segments; a trailing remainder of fewer than ``size / 2`` units joins the
        last full segment.

    Raises:
        ValueError: ``size`` < 1, or longer than the traverse (naming the scale).
    """
    name = name or f"s{size}"
    if isinstance(size, bool) or int(size) != size or size < 1:
        raise ValueError(f"scale {name}: segment length must be an int >= 1, got {size!r}")
    size, n_units = int(size), int(n_units)
    if size > n_units:
        raise ValueError(f"scale {name}: segments of {size} units are longer than the traverse ({n_units} units)")
    n_full, rest = divmod(n_units, size)
    starts = list(range(0, n_full * size, size))
    ends = [s + size for s in starts]
    if rest and 2 * rest >= size:
        starts.append(n_full * size)
        ends.append(n_units)
    else:
        ends[-1] = n_units  # a short remainder joins the last full segment
    starts_t, ends_t = torch.tensor(starts), torch.tensor(ends)
    labels = torch.repeat_interleave(torch.arange(len(starts)), ends_t - starts_t)  # (N,)
    return Segments(name, size, starts_t, ends_t, labels)


@dataclass(frozen=True, eq=False)
class QueryWindows:
    """Where the query is read: one window per anchor, and which anchor answers each frame.

    Attributes:
        anchors: (A,) long, the last query index of each window (``anchor: end``).
        of_frame: (Q,) long, the anchor whose answer each query index takes.
        starts: (A,) long, the first query index of each anchor's query segment (the
            position of a frame in its segment is ``index - starts[of_frame]``).
    """

    anchors: torch.Tensor
    of_frame: torch.Tensor
    starts: torch.Tensor


def query_windows(n_query: int, size: int, mode: str) -> QueryWindows:
    """The query windows of ``mode`` at the finest segment length ``size``.

    Args:
        n_query: Q, query length in index units.
        size: S_1, the finest segment length.
        mode: "disjoint" (consecutive query segments cut like the reference's, each
            anchored at its last index, every index answered by its segment) or
            "sliding" (a window ending at every index, which answers itself).

    Returns:
        The QueryWindows.
    """
    if mode == "sliding":
        every = torch.arange(int(n_query))
        # the window [t - S_1 + 1, t] is the query segment of frame t (fewer frames at the start)
        return QueryWindows(every, every, (every - int(size) + 1).clamp_min(0))
    if mode != "disjoint":
        raise ValueError(f"query_segments must be 'disjoint' or 'sliding', got {mode!r}")
    segs = cut_segments(n_query, min(int(size), int(n_query)), name=f"query s{size}")
    return QueryWindows(segs.ends - 1, segs.labels, segs.starts)


def finest_map(coarse: Segments, fine: Segments, mode: str = "copy") -> torch.Tensor:
    """How each coarse segment's firing reaches the finest segments (Eq. 3).

    "copy": a coarse segment supports every fine segment it covers with its own score
    (nested segments, every S_p a multiple of S_1: each fine segment copies its parent;
    otherwise the overlap-weighted mean of the coarse segments over it). "share": the
    coarse score is shared among the fine segments it covers by overlap, so each scale's
    mapped firing still sums to one over the finest segments and scales weigh alike in
    the sum of Eq. 5 (with "copy" a scale of S_p weighs S_p / S_1 times the finest).

    Args:
        coarse: segments of a coarser scale. fine: the finest scale's, over the same units.
        mode: "copy" or "share".

    Returns:
        (n_coarse, n_fine) float64 W: "copy" W[c, f] = |c ∩ f| / |f| (columns sum to one),
        "share" W[c, f] = |c ∩ f| / |c| (rows sum to one).
    """
    if coarse.labels.numel() != fine.labels.numel():
        raise ValueError(
            f"scales {coarse.name} and {fine.name} cut traverses of different lengths "
            f"({coarse.labels.numel()} and {fine.labels.numel()} units)"
        )
    overlap = torch.zeros(coarse.n_segments, fine.n_segments, dtype=torch.float64)
    ones = torch.ones(fine.labels.numel(), dtype=torch.float64)
    overlap.index_put_((coarse.labels, fine.labels), ones, accumulate=True)  # frames in c ∩ f
    if mode == "copy":
        return overlap / fine.lengths.to(torch.float64)[None]
    if mode == "share":
        return overlap / coarse.lengths.to(torch.float64)[:, None]
    raise ValueError(f"finest mapping must be 'copy' or 'share', got {mode!r}")
