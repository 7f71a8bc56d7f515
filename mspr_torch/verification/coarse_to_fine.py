"""Coarse-to-fine multi-scale verification (Chen et al. 2016, §3.6, Algorithm 2, Eq. 9).

All scales share the query windows' anchor frames: for each query window of the
smallest scale S_1, every scale S_c takes the window of S_c frames with the same
anchor (its last frame for ``anchor="end"``, its middle for ``"center"``). Each
scale's window costs come from the same :class:`~mspr_torch.matching.SequenceMatcher`;
a :class:`~mspr_torch.verification.rules.CombinationRule` turns them into the final
answer, and a hierarchy policy (:mod:`mspr_torch.verification.hierarchy`) says which
windows are verified with how many scales. Everything runs in chunks of query windows,
so no scale's full (Q, R) cost matrix is held.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from mspr_torch.match import Match
from mspr_torch.matching.single_scale import (
    ScaleDistances,
    ScaleEmbeddings,
    ScaleMatch,
    SequenceMatcher,
    WorkBuffers,
    anchor_offset,
)
from mspr_torch.verification.hierarchy import FullHierarchy, HierarchyPolicy, PartialHierarchy
from mspr_torch.verification.rules import CombinationRule, FusedRule, WindowChunk


def _chunks_of_runs(todo: torch.Tensor, width: int, max_gap: int) -> list[torch.Tensor]:
    """The sorted window indices ``todo`` cut into chunks for the sequence sums.

    A chunk's sums cover every query row from its first window to its last, so a chunk
    across a gap between its windows sums rows that no window reads. Where the speed
    changes, the windows verified by the short scales alone interleave with the others
    along the route, and chunks of ``width`` windows taken in order summed 1.28 rows
    per window for ``multi_scale`` on the demo route without odometry. Here a chunk ends
    where the next window is more than ``max_gap`` windows on (a cut costs about a
    window's length of rows) and before it would span ``width`` windows; contiguous
    windows give the chunks of ``width`` as before.

    Args:
        todo: (n,) long sorted window indices.  width: most windows a chunk spans.
        max_gap: the longest step between neighbouring windows kept inside a chunk
            (>= 1; contiguous windows step by 1).

    Returns:
        Consecutive slices of ``todo`` that cover it.
    """
    if max_gap < 1 or width < 1:
        raise ValueError(f"width and max_gap must be >= 1, got {width} and {max_gap}")
    n = todo.numel()
    if n == 0:
        return []
    idx = todo.tolist()
    cuts = (torch.nonzero(todo[1:] - todo[:-1] > max_gap).squeeze(1) + 1).tolist() + [n]
    chunks, i = [], 0
    for end in cuts:  # one run of windows without a long gap: pieces spanning < width
        while i < end:
            j = bisect.bisect_left(idx, idx[i] + width, i, end)
            chunks.append(todo[i:j])
            i = j
    return chunks


@dataclass(frozen=True)
class MultiScaleMatch:
    """Result of multi-scale verification.

    Attributes:
        match: the final per-query-frame Match.
        per_scale: each scale's own hypotheses (unrestricted argmin, Eq. 8) for the
            windows sharing the final match's anchors, smallest scale first (for plots).
        sizes: window lengths S, smallest first.
        mode: the name of the combination rule used.
    """

    match: Match
    per_scale: tuple[ScaleMatch, ...]
    sizes: tuple[int, ...]
    mode: str


class CoarseToFine(nn.Module):
    """Multi-scale verification of sequence hypotheses.

    Args:
        rule: how the coarse scales decide the fine answer (default ``FusedRule()``;
            ``PaperRule(fine_margin=0)`` with ``FullHierarchy()`` is Algorithm 2).
        hierarchy: which windows are verified with how many scales (default
            ``PartialHierarchy()``: the scales that fit around each anchor).
        matcher: the SequenceMatcher giving stride, anchor, normalisation and chunking
            (the pipeline passes the one built from ``conf/matching``); default
            ``SequenceMatcher()``. It must match at equal speed.
    """

    def __init__(
        self,
        *,
        rule: CombinationRule | None = None,
        hierarchy: HierarchyPolicy | None = None,
        matcher: SequenceMatcher | None = None,
    ) -> None:
        super().__init__()
        rule = FusedRule() if rule is None else rule
        hierarchy = PartialHierarchy() if hierarchy is None else hierarchy
        if not isinstance(rule, CombinationRule):
            raise TypeError(f"rule must be a CombinationRule (e.g. FusedRule()), got {rule!r}")
        if not isinstance(hierarchy, (FullHierarchy, PartialHierarchy)):
            raise TypeError(
                f"hierarchy must be FullHierarchy() or PartialHierarchy(...), got {hierarchy!r}"
            )
        self.rule = rule
        self.hierarchy = hierarchy
        self.matcher = matcher if matcher is not None else SequenceMatcher()
        if self.matcher.speeds is not None:
            raise ValueError(
                f"CoarseToFine needs equal-speed matching, got matcher speeds {self.matcher.speeds}; "
                f"resample both traverses by distance (mspr_torch.matching.resample_by_distance) "
                f"or use single-scale speed search"
            )

    @property
    def mode(self) -> str:
        """Name of the combination rule (``metrics.json``'s ``mode``)."""
        return self.rule.name

    def extra_repr(self) -> str:
        return f"rule={self.rule!r}, hierarchy={self.hierarchy!r}"

    def _check(self, scales: Sequence[ScaleEmbeddings]) -> list[ScaleEmbeddings]:
        if len(scales) == 0:
            raise ValueError("scales must hold at least one ScaleEmbeddings")
        scales = sorted(scales, key=lambda s: s.size)
        first = scales[0]
        for s in scales[1:]:
            if (s.n_query, s.n_ref) != (
                first.n_query,
                first.n_ref,
            ) or s.device != first.device:
                raise ValueError(
                    f"all scales must cover the same traverses on one device: scale {s.size} has "
                    f"(Q, R) = ({s.n_query}, {s.n_ref}) on {s.device}, scale {first.size} has "
                    f"({first.n_query}, {first.n_ref}) on {first.device}"
                )
            if s.size == first.size:
                raise ValueError(f"scale sizes must be distinct, got {s.size} twice")
        return scales

    def forward(
        self,
        scales: Sequence[ScaleEmbeddings | ScaleDistances],
        *,
        hierarchy_sizes: Sequence[int] | None = None,
        max_scales: torch.Tensor | None = None,
        scale_limit: torch.Tensor | None = None,
        last_window_only: bool = False,
    ) -> MultiScaleMatch:
        """Verify the smallest scale's hypotheses with the coarser scales.

        Args:
            scales: one ScaleEmbeddings per scale (any order; query (M, Q, E), ref
                (M, R, E), all with the same Q and R), or one ScaleDistances each
                (the (M, Q, R) distances of those embeddings).
            hierarchy_sizes: the window lengths of the whole hierarchy when some of its
                longest scales are left out of ``scales`` (e.g. longer than this query):
                a partial hierarchy counts them as absent everywhere. None: ``scales``.
            max_scales: optional (Q,) long, the most scales (the smallest first) a
                window anchored at each query frame may use, e.g. so that hypotheses
                compared frame by frame use the same scales. Scales left out so count
                as absent (a partial hierarchy's confidence falls with them).
            scale_limit: optional (Q,) long, the hierarchy at each anchor frame: windows
                anchored there are verified, and their confidence calibrated, as if the
                hierarchy held only that many smallest scales (scales unfit for the
                place, e.g. windows too long to follow a changing speed, not absent
                evidence). A full hierarchy answers those windows with all of them.
            last_window_only: verify only the last fine window (the streaming
                localiser's current frame); every other frame gets no answer. Each
                window is verified on its own, so its answer is the one it gets among all.

        Returns:
            MultiScaleMatch (final Match over the Q query frames, per-scale hypotheses).
        """
        scales = self._check(scales)
        mt = self.matcher
        fine = scales[0]
        s1, n_q, n_r = fine.size, fine.n_query, fine.n_ref
        dev, dtype = fine.device, fine.dtype
        alpha = [anchor_offset(s.size, mt.anchor) for s in scales]
        starts1 = mt.window_starts(s1, n_q, dev)  # (K,)
        if last_window_only:
            starts1 = starts1[-1:]
        anchors = starts1 + alpha[0]
        # Scales whose window fits around each anchor. A window of S frames fits when
        # anchor >= alpha(S) and anchor + S - alpha(S) <= Q; both bounds grow with S
        # for either anchor, so the scales that fit are always the n smallest.
        n_avail = torch.zeros_like(anchors)
        for s, a in zip(scales, alpha):
            w = anchors - a
            n_avail += ((w >= 0) & (w + s.size <= n_q)).long()
        if max_scales is not None:
            if max_scales.shape != (n_q,):
                raise ValueError(f"max_scales must be (Q,) = ({n_q},), got {tuple(max_scales.shape)}")
            n_avail = torch.minimum(n_avail, max_scales.to(dev)[anchors])
        sizes = [s.size for s in scales]
        full_sizes = tuple(sizes) if hierarchy_sizes is None else tuple(sorted(hierarchy_sizes))
        if full_sizes[: len(sizes)] != tuple(sizes):
            raise ValueError(
                f"hierarchy_sizes {list(full_sizes)} must start with the given scales' sizes {sizes}"
            )
        n_full = torch.full_like(anchors, len(full_sizes))  # the hierarchy each window belongs to
        if scale_limit is not None:
            if scale_limit.shape != (n_q,):
                raise ValueError(f"scale_limit must be (Q,) = ({n_q},), got {tuple(scale_limit.shape)}")
            n_full = scale_limit.to(dev)[anchors].clamp(1, len(full_sizes))
            n_avail = torch.minimum(n_avail, n_full)
        n_win = anchors.numel()
        inf = float("inf")
        # Per-scale hypotheses (unrestricted argmin) and the final choice, per window.
        hyp_start = torch.full((len(scales), n_win), -1, dtype=torch.long, device=dev)
        hyp_cost = torch.full((len(scales), n_win), inf, dtype=dtype, device=dev)
        hyp_head = torch.zeros((len(scales), n_win), dtype=torch.long, device=dev)
        final_start = torch.full((n_win,), -1, dtype=torch.long, device=dev)
        final_cost = torch.full((n_win,), inf, dtype=dtype, device=dev)
        per_chunk = mt.windows_per_chunk()
        buffers = WorkBuffers()  # one pair for every chunk of every scale
        groups = [  # (windows, scales they use, their hierarchy), one hierarchy after the other
            (torch.nonzero((n_avail == n_sc) & (n_full == g)).squeeze(1), n_sc, full_sizes[:g])
            for g in torch.unique(n_full).tolist()
            for n_sc in self.hierarchy.scale_counts(min(g, len(scales)))
        ]
        for todo, n_sc, group_sizes in groups:
            sub, sub_alpha = scales[:n_sc], alpha[:n_sc]
            for win in _chunks_of_runs(todo, per_chunk, max_gap=sizes[n_sc - 1]):  # (k,) window indices
                anc = anchors[win]
                rows = []  # per available scale (k, P_s) costs
                for si, (s, a) in enumerate(zip(sub, sub_alpha)):
                    cost, best, arg, head = mt.window_best(
                        s, anc - a, normalise_windows=self.rule.normalise_windows, buffers=buffers
                    )
                    hyp_start[si, win] = arg
                    hyp_cost[si, win] = best
                    hyp_head[si, win] = head
                    rows.append(cost)
                chunk = WindowChunk(
                    rows, hyp_start[:n_sc, win], tuple(sizes[:n_sc]), tuple(sub_alpha), group_sizes
                )
                start, conf = self.rule.combine(chunk, self.hierarchy)
                final_start[win], final_cost[win] = start, conf
        final_cost = self.rule.finalise(final_cost, n_avail, self.hierarchy)
        final_start = torch.where(torch.isfinite(final_cost), final_start, -1)
        ones = torch.ones(n_win, dtype=torch.float64, device=dev)
        match = mt.frame_match(starts1, final_start, final_cost, ones, s1, n_q, n_r)
        per_scale = []
        for si, (s, a) in enumerate(zip(scales, alpha)):
            ws = anchors - a
            m_s = mt.frame_match(ws, hyp_start[si], hyp_cost[si], ones, s.size, n_q, n_r)
            per_scale.append(
                ScaleMatch(
                    s.size, m_s, ws, hyp_start[si], hyp_cost[si], hyp_head[si], ones.to(dtype)
                )
            )
        return MultiScaleMatch(match, tuple(per_scale), tuple(s.size for s in scales), self.mode)
