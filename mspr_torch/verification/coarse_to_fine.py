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
class WindowAnswers:
    """Every window's answer before the rule's final adjustment, and what it was verified with.

    Attributes:
        start: (K,) long final reference start per fine window (-1: none).
        cost: (K,) its confidence (+inf: not verified).
        n_scales: (K,) long scales available to each window (the rule's ``finalise`` reads it).
        hyp_start, hyp_cost, hyp_head: (C, K) each scale's own hypothesis per window
            (-1 / +inf / 0 where the scale was not used).
    """

    start: torch.Tensor
    cost: torch.Tensor
    n_scales: torch.Tensor
    hyp_start: torch.Tensor
    hyp_cost: torch.Tensor
    hyp_head: torch.Tensor


@dataclass(frozen=True)
class LimitedAlternative:
    """What :meth:`CoarseToFine.with_scale_limit` needs to answer as a smaller hierarchy would.

    Attributes:
        limit: L, the hierarchy of the L smallest scales the alternative verified with.
        hierarchy: the window lengths of the whole hierarchy.
        full: every window's answer with the whole hierarchy (as verified).
        limited: every window's answer had it been limited to L scales.
        anchors: (K,) long each fine window's anchor frame.
        starts: (K,) long each fine window's first query frame.
        n_query, n_ref: Q and R.
    """

    limit: int
    hierarchy: tuple[int, ...]
    full: WindowAnswers
    limited: WindowAnswers
    anchors: torch.Tensor
    starts: torch.Tensor
    n_query: int
    n_ref: int


@dataclass(frozen=True)
class MultiScaleMatch:
    """Result of multi-scale verification.

    Attributes:
        match: the final per-query-frame Match.
        per_scale: each scale's own hypotheses (unrestricted argmin, Eq. 8) for the
            windows sharing the final match's anchors, smallest scale first (for plots).
        sizes: window lengths S, smallest first.
        mode: the name of the combination rule used.
        alternative: with ``CoarseToFine(..., alternative_limit=L)``, every window's
            answer under the L smallest scales too (for :meth:`CoarseToFine.with_scale_limit`);
            None otherwise.
    """

    match: Match
    per_scale: tuple[ScaleMatch, ...]
    sizes: tuple[int, ...]
    mode: str
    alternative: LimitedAlternative | None = None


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
        alternative_limit: int | None = None,
        scale_frames: bool = True,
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
            alternative_limit: L < the hierarchy's scales: also answer every window as
                ``scale_limit`` = L would (from the same window costs, so only the rule
                runs twice), kept in the result's ``alternative`` for
                :meth:`with_scale_limit`; not with ``scale_limit`` or ``last_window_only``.
            scale_frames: False leaves each per-scale hypothesis's ``match`` (its answers per
                query frame) None: a caller that reads only the windows' hypotheses (the
                streaming localiser, one window per call) saves the work.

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
        if alternative_limit is not None:
            if scale_limit is not None or last_window_only:
                raise ValueError("alternative_limit goes without scale_limit and last_window_only")
            if not (isinstance(alternative_limit, int) and 1 <= alternative_limit < len(full_sizes)):
                raise ValueError(f"alternative_limit must be an int in 1..{len(full_sizes) - 1} (fewer than "
                                 f"the hierarchy's {len(full_sizes)} scales), got {alternative_limit!r}")
        full = self._empty_answers(len(scales), n_avail, dtype)
        limited = None
        if alternative_limit is not None:  # every window's hierarchy is the whole one: L as the alternative
            limited = self._empty_answers(len(scales), n_avail.clamp(max=alternative_limit), dtype)
        per_chunk = mt.windows_per_chunk()
        buffers = WorkBuffers()  # one pair for every chunk of every scale
        for todo, n_sc, group_sizes, alt in self._groups(n_avail, n_full, alternative_limit, full_sizes,
                                                         len(scales)):
            sub, sub_alpha = scales[:n_sc], alpha[:n_sc]
            for win in _chunks_of_runs(todo, per_chunk, max_gap=sizes[n_sc - 1]):  # (k,) window indices
                anc = anchors[win]
                rows, hyp = [], []  # per available scale (k, P_s) costs, and its own best starts
                for si, (s, a) in enumerate(zip(sub, sub_alpha)):
                    cost, best, arg, head = mt.window_best(
                        s, anc - a, normalise_windows=self.rule.normalise_windows, buffers=buffers
                    )
                    hyp.append((arg, best, head))
                    rows.append(cost)
                if group_sizes is not None:  # the windows' own hierarchy
                    self._combine(full, win, rows, hyp, sizes, sub_alpha, group_sizes)
                if alt is not None:  # as the L smallest scales would answer them
                    n_alt, alt_sizes = alt
                    self._combine(limited, win, rows[:n_alt], hyp[:n_alt], sizes, sub_alpha, alt_sizes)
        match, per_scale = self._finish(full, starts1, anchors, alpha, scales, n_q, n_r, scale_frames)
        alternative = None
        if limited is not None:
            alternative = LimitedAlternative(alternative_limit, full_sizes, full, limited, anchors, starts1, n_q, n_r)
        return MultiScaleMatch(match, per_scale, tuple(sizes), self.mode, alternative)

    def with_scale_limit(
        self, result: MultiScaleMatch, scales: Sequence[ScaleEmbeddings | ScaleDistances], scale_limit: torch.Tensor
    ) -> MultiScaleMatch:
        """The answers :meth:`forward` gives with ``scale_limit``, from a result verified with
        ``alternative_limit`` on the same scales and arguments: no window costs again.

        Args:
            result: ``forward(scales, ..., alternative_limit=L)``.
            scales: the scales that result verified (for their sizes and anchor offsets).
            scale_limit: (Q,) long per query frame, L or at least the whole hierarchy.

        Returns:
            MultiScaleMatch as ``forward(scales, ..., scale_limit=scale_limit)``, up to the
            rounding of sums over other chunks of windows.
        """
        alt = result.alternative
        if alt is None:
            raise ValueError("with_scale_limit needs a result verified with alternative_limit")
        if scale_limit.shape != (alt.n_query,):
            raise ValueError(f"scale_limit must be (Q,) = ({alt.n_query},), got {tuple(scale_limit.shape)}")
        scales = self._check(scales)
        at = scale_limit.to(alt.anchors.device)[alt.anchors]
        other = (at != alt.limit) & (at < len(alt.hierarchy))
        if bool(other.any()):
            raise ValueError(f"scale_limit holds {sorted(set(at[other].tolist()))}: this result answers with "
                             f"{alt.limit} scales or the whole hierarchy ({len(alt.hierarchy)}) only")
        lim = at == alt.limit

        def pick(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return torch.where(lim, b, a)

        f, g = alt.full, alt.limited
        merged = WindowAnswers(
            pick(f.start, g.start), pick(f.cost, g.cost), pick(f.n_scales, g.n_scales),
            pick(f.hyp_start, g.hyp_start), pick(f.hyp_cost, g.hyp_cost), pick(f.hyp_head, g.hyp_head),
        )
        alpha = [anchor_offset(s.size, self.matcher.anchor) for s in scales]
        match, per_scale = self._finish(merged, alt.starts, alt.anchors, alpha, scales, alt.n_query, alt.n_ref)
        return MultiScaleMatch(match, per_scale, result.sizes, self.mode)

    @staticmethod
    def _empty_answers(n_scales: int, n_avail: torch.Tensor, dtype: torch.dtype) -> WindowAnswers:
        """No answer yet for any of the K windows, which have ``n_avail`` (K,) scales each."""
        inf, n_win, dev = float("inf"), n_avail.numel(), n_avail.device
        return WindowAnswers(
            torch.full((n_win,), -1, dtype=torch.long, device=dev),
            torch.full((n_win,), inf, dtype=dtype, device=dev),
            n_avail,
            torch.full((n_scales, n_win), -1, dtype=torch.long, device=dev),
            torch.full((n_scales, n_win), inf, dtype=dtype, device=dev),
            torch.zeros((n_scales, n_win), dtype=torch.long, device=dev),
        )

    def _groups(
        self,
        n_avail: torch.Tensor,
        n_full: torch.Tensor,
        limit: int | None,
        full_sizes: tuple[int, ...],
        n_given: int,
    ) -> list[tuple[torch.Tensor, int, tuple[int, ...] | None, tuple[int, tuple[int, ...]] | None]]:
        """The windows verified together: (windows, scales computed, their own hierarchy or None
        where only the alternative wants them, (scales, hierarchy) of the alternative or None).

        A window of hierarchy g with C' scales available is verified when C' is one of the
        policy's ``scale_counts(g)``; as the alternative (only where g is the whole
        hierarchy), with min(C', L) scales of a hierarchy of L.
        """
        def verified(n_sc: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
            ok = torch.zeros_like(n_sc, dtype=torch.bool)
            for gv in torch.unique(g).tolist():
                counts = torch.tensor(self.hierarchy.scale_counts(min(gv, n_given)), device=n_sc.device)
                ok |= (g == gv) & torch.isin(n_sc, counts)
            return ok

        own = verified(n_avail, n_full)
        key_own = torch.where(own, n_full, 0)
        if limit is None:
            alt_sc = torch.zeros_like(n_avail)
        else:
            alt_sc = n_avail.clamp(max=limit)
            alt_sc = torch.where(verified(alt_sc, torch.full_like(n_full, limit)), alt_sc, 0)
        # scales computed: the window's own C' (where verified), else only the alternative's
        n_sc = torch.where(own, n_avail, alt_sc)
        groups = []
        for g, c, a in torch.unique(torch.stack([key_own, n_sc, alt_sc]), dim=1).t().tolist():
            if c == 0:
                continue
            todo = torch.nonzero((key_own == g) & (n_sc == c) & (alt_sc == a)).squeeze(1)
            alt = None if a == 0 else (a, full_sizes[:limit])
            groups.append((todo, c, full_sizes[:g] if g else None, alt))
        return groups

    def _combine(
        self,
        out: WindowAnswers,
        win: torch.Tensor,
        rows: list[torch.Tensor],
        hyp: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
        sizes: list[int],
        alpha: Sequence[int],
        group_sizes: tuple[int, ...],
    ) -> None:
        """The rule's answers for windows ``win`` from the C' scales of ``rows``, into ``out``."""
        n_sc = len(rows)
        for si, (arg, best, head) in enumerate(hyp):
            out.hyp_start[si, win] = arg
            out.hyp_cost[si, win] = best
            out.hyp_head[si, win] = head
        chunk = WindowChunk(rows, out.hyp_start[:n_sc, win], tuple(sizes[:n_sc]), tuple(alpha[:n_sc]), group_sizes)
        out.start[win], out.cost[win] = self.rule.combine(chunk, self.hierarchy)

    def _finish(
        self,
        answers: WindowAnswers,
        starts1: torch.Tensor,
        anchors: torch.Tensor,
        alpha: Sequence[int],
        scales: Sequence[ScaleEmbeddings | ScaleDistances],
        n_q: int,
        n_r: int,
        scale_frames: bool = True,
    ) -> tuple[Match, tuple[ScaleMatch, ...]]:
        """The final Match over the query frames and each scale's hypotheses, from every window's answer
        (``scale_frames``: with each scale's Match over the query frames, else None)."""
        mt = self.matcher
        final_cost = self.rule.finalise(answers.cost, answers.n_scales, self.hierarchy)
        final_start = torch.where(torch.isfinite(final_cost), answers.start, -1)
        ones = torch.ones(anchors.numel(), dtype=torch.float64, device=anchors.device)
        match = mt.frame_match(starts1, final_start, final_cost, ones, scales[0].size, n_q, n_r)
        per_scale = []
        for si, (s, a) in enumerate(zip(scales, alpha)):
            ws = anchors - a
            hs, hc, hh = answers.hyp_start[si], answers.hyp_cost[si], answers.hyp_head[si]
            m_s = mt.frame_match(ws, hs, hc, ones, s.size, n_q, n_r) if scale_frames else None
            per_scale.append(ScaleMatch(s.size, m_s, ws, hs, hc, hh, ones.to(hc.dtype)))
        return match, tuple(per_scale)
