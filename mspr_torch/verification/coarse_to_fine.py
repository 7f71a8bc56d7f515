"""Coarse-to-fine multi-scale verification (Chen et al. 2016, §3.6, Algorithm 2, Eq. 9).

All scales share the query windows' anchor frames: for each query window of the
smallest scale S_1, every scale S_c takes the window of S_c frames with the same
anchor (its last frame for ``anchor="end"``, its middle for ``"center"``). Query
windows for which some scale's window does not fit in the query traverse get no
answer. Three combination rules (``mode``):

``"paper"`` -- Algorithm 2 as written. Every coarser scale S_c matches its window
over the whole reference, giving a start P(S_c); the smallest scale then searches
only the starts in [P(S_c) - m, P(S_c) + S_c - S_1 + m] (``fine_margin`` m; m = 0
is the paper), giving one candidate per coarser scale with its fine cost; the
answer is the candidate with the lowest fine cost (Eq. 9), and that cost is the
confidence.

``"coherence"`` -- the rule of the earlier multi-scale papers: the smallest scale's
own hypothesis is accepted only when every coarser scale's matched reference window
overlaps it (within ``fine_margin`` frames); rejected windows get no answer (index
-1, cost +inf), so they count as missed and never as false positives.

``"fused"`` (default) -- makes the coarse scales' evidence count in the decision and
in the confidence, not only in narrowing the search. Each scale's window cost row is
z-scored over all reference starts (comparable across scales and heads); a fine start
p is scored by the weighted mean over scales of their z-scored costs at the same
alignment (scale S_c's reference start p + a_1 - a_c, a_s the anchor offsets; weights
equal, sqrt S or S, default S: on GardensPoint and Corridor with PCA pixel features,
equal weights let the noisy short windows overrule the long ones); the answer is the
lowest score among the paper's candidate ranges (with margin, ``restrict=True``) or
among all starts (``restrict=False``), and that score is the confidence. With ``"end"``
anchors the fine window's aligned position is the top of the paper's range, so a
margin of a couple of frames keeps one-frame offsets between traverses reachable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import nn

from mspr_torch.match import Match
from mspr_torch.matching.single_scale import (
    ScaleEmbeddings,
    ScaleMatch,
    SequenceMatcher,
    anchor_offset,
)

MODES = ("paper", "coherence", "fused")
WEIGHTINGS = ("equal", "sqrt_length", "length")


@dataclass(frozen=True)
class MultiScaleMatch:
    """Result of multi-scale verification.

    Attributes:
        match: the final per-query-frame Match.
        per_scale: each scale's own hypotheses (unrestricted argmin, Eq. 8) for the
            windows sharing the final match's anchors, smallest scale first (for plots).
        sizes: window lengths S, smallest first.
        mode: the combination rule used.
    """

    match: Match
    per_scale: tuple[ScaleMatch, ...]
    sizes: tuple[int, ...]
    mode: str


class CoarseToFine(nn.Module):
    """Multi-scale verification of sequence hypotheses.

    Args:
        mode: "paper" (Algorithm 2), "coherence" (cross-scale overlap rule) or "fused".
        fine_margin: frames added on both sides of the fine search range (paper: 0) and
            the overlap tolerance of "coherence".
        restrict: "fused" only: search the coarse candidate ranges (True) or all starts.
        scale_weights: "fused" only: weight of each scale's z-scored cost in the mean:
            "equal", "sqrt_length" (sqrt S) or "length" (S).
        matcher: the SequenceMatcher giving stride, anchor, normalisation and chunking
            (the pipeline passes the one built from ``conf/matching``); default
            ``SequenceMatcher()``. Speed search is single-scale only.
    """

    def __init__(
        self,
        *,
        mode: str = "fused",
        fine_margin: int = 2,
        restrict: bool = True,
        scale_weights: str = "length",
        matcher: SequenceMatcher | None = None,
    ) -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if not isinstance(fine_margin, int) or fine_margin < 0:
            raise ValueError(f"fine_margin must be a non-negative int (frames), got {fine_margin!r}")
        self.mode = mode
        self.fine_margin = fine_margin
        self.restrict = bool(restrict)
        if scale_weights not in WEIGHTINGS:
            raise ValueError(f"scale_weights must be one of {WEIGHTINGS}, got {scale_weights!r}")
        self.scale_weights = scale_weights
        self.matcher = matcher if matcher is not None else SequenceMatcher()
        if self.matcher.speeds is not None:
            raise ValueError(
                f"CoarseToFine needs equal-speed matching, got matcher speeds {self.matcher.speeds}; "
                f"resample both traverses by distance (mspr_torch.matching.resample_by_distance) "
                f"or use single-scale speed search"
            )

    def _check(self, scales: Sequence[ScaleEmbeddings]) -> list[ScaleEmbeddings]:
        if len(scales) == 0:
            raise ValueError("scales must hold at least one ScaleEmbeddings")
        scales = sorted(scales, key=lambda s: s.size)
        first = scales[0]
        for s in scales[1:]:
            if (s.n_query, s.n_ref) != (first.n_query, first.n_ref) or s.query.device != first.query.device:
                raise ValueError(
                    f"all scales must cover the same traverses on one device: scale {s.size} has "
                    f"(Q, R) = ({s.n_query}, {s.n_ref}) on {s.query.device}, scale {first.size} has "
                    f"({first.n_query}, {first.n_ref}) on {first.query.device}"
                )
            if s.size == first.size:
                raise ValueError(f"scale sizes must be distinct, got {s.size} twice")
        return scales

    def forward(self, scales: Sequence[ScaleEmbeddings]) -> MultiScaleMatch:
        """Verify the smallest scale's hypotheses with the coarser scales.

        Args:
            scales: one ScaleEmbeddings per scale (any order; query (M, Q, E), ref
                (M, R, E), all with the same Q and R).

        Returns:
            MultiScaleMatch (final Match over the Q query frames, per-scale hypotheses).
        """
        scales = self._check(scales)
        mt = self.matcher
        fine = scales[0]
        s1, n_q, n_r = fine.size, fine.n_query, fine.n_ref
        dev, dtype = fine.query.device, fine.query.dtype
        alpha = [anchor_offset(s.size, mt.anchor) for s in scales]
        starts1 = mt.window_starts(s1, n_q, dev)  # (K,)
        anchors = starts1 + alpha[0]
        valid = torch.ones_like(anchors, dtype=torch.bool)
        for s, a in zip(scales, alpha):
            w = anchors - a
            valid &= (w >= 0) & (w + s.size <= n_q)
        n_win = anchors.numel()
        inf = float("inf")
        # Per-scale hypotheses (unrestricted argmin) and the final choice, per window.
        hyp_start = torch.full((len(scales), n_win), -1, dtype=torch.long, device=dev)
        hyp_cost = torch.full((len(scales), n_win), inf, dtype=dtype, device=dev)
        hyp_head = torch.zeros((len(scales), n_win), dtype=torch.long, device=dev)
        final_start = torch.full((n_win,), -1, dtype=torch.long, device=dev)
        final_cost = torch.full((n_win,), inf, dtype=dtype, device=dev)
        todo = torch.nonzero(valid).squeeze(1)
        per_chunk = mt.windows_per_chunk()
        m = self.fine_margin
        p1 = torch.arange(n_r - s1 + 1, device=dev)  # fine reference starts
        for c0 in range(0, todo.numel(), per_chunk):
            win = todo[c0 : c0 + per_chunk]  # (k,) window indices
            anc = anchors[win]
            rows = []  # per scale (k, P_s) costs
            for si, (s, a) in enumerate(zip(scales, alpha)):
                cost, choice = mt.window_costs(s, anc - a, normalise_windows=self.mode == "fused")
                best, arg = cost.min(dim=1)
                hyp_start[si, win] = arg
                hyp_cost[si, win] = best
                hyp_head[si, win] = choice.gather(1, arg[:, None]).squeeze(1)
                rows.append(cost)
            fine_cost = rows[0]  # (k, P_1)
            if len(scales) == 1:
                final_start[win], final_cost[win] = hyp_start[0, win], hyp_cost[0, win]
                continue
            # Candidate ranges of the coarse scales: [P_c - m, P_c + S_c - S_1 + m].
            lo = torch.stack([hyp_start[c, win] - m for c in range(1, len(scales))])  # [C, k]
            hi = torch.stack(
                [hyp_start[c, win] + scales[c].size - s1 + m for c in range(1, len(scales))]
            )
            in_range = (p1[None, None] >= lo[..., None]) & (p1[None, None] <= hi[..., None])  # [C,k,P1]
            if self.mode == "paper":
                masked = torch.where(in_range, fine_cost[None], torch.full_like(fine_cost[None], inf))
                cand_cost, cand_start = masked.min(dim=2)  # [C, k]
                best_c = cand_cost.argmin(dim=0)  # lowest fine cost; ties -> finer coarse scale
                final_cost[win] = cand_cost.gather(0, best_c[None]).squeeze(0)
                final_start[win] = cand_start.gather(0, best_c[None]).squeeze(0)
            elif self.mode == "coherence":
                p = hyp_start[0, win]
                ok = torch.ones_like(p, dtype=torch.bool)
                for c in range(1, len(scales)):
                    pc = hyp_start[c, win]
                    ok &= (p - m < pc + scales[c].size) & (pc < p + s1 + m)
                final_start[win] = torch.where(ok, p, -1)
                final_cost[win] = torch.where(ok, hyp_cost[0, win], torch.full_like(hyp_cost[0, win], inf))
            else:
                fused = self._fused_scores(rows, scales, alpha, self._weights(scales))  # [k, P1]
                if self.restrict:
                    fused = torch.where(in_range.any(0), fused, torch.full_like(fused, inf))
                best, arg = fused.min(dim=1)
                final_cost[win] = best
                final_start[win] = torch.where(torch.isfinite(best), arg, -1)
        ones = torch.ones(n_win, dtype=torch.float64, device=dev)
        match = mt.frame_match(starts1, final_start, final_cost, ones, s1, n_q, n_r)
        per_scale = []
        for si, (s, a) in enumerate(zip(scales, alpha)):
            ws = anchors - a
            m_s = mt.frame_match(ws, hyp_start[si], hyp_cost[si], ones, s.size, n_q, n_r)
            per_scale.append(
                ScaleMatch(s.size, m_s, ws, hyp_start[si], hyp_cost[si], hyp_head[si], ones.to(dtype))
            )
        return MultiScaleMatch(match, tuple(per_scale), tuple(s.size for s in scales), self.mode)

    def _weights(self, scales: list[ScaleEmbeddings]) -> list[float]:
        if self.scale_weights == "equal":
            w = [1.0 for _ in scales]
        elif self.scale_weights == "sqrt_length":
            w = [float(s.size) ** 0.5 for s in scales]
        else:
            w = [float(s.size) for s in scales]
        total = sum(w)
        return [v / total for v in w]

    @staticmethod
    def _fused_scores(
        rows: list[torch.Tensor], scales: list[ScaleEmbeddings], alpha: list[int], weights: list[float]
    ) -> torch.Tensor:
        """Mean over scales of z-scored window costs at the alignment of each fine start.

        Args:
            rows: per scale (k, R - S_s + 1) z-scored costs. scales, alpha: sizes and
                anchor offsets. weights: per scale, summing to 1.

        Returns:
            (k, R - S_1 + 1) fused scores; +inf where a scale's aligned window leaves
            the reference.
        """
        fine = rows[0]
        total = fine * weights[0]
        n_p1 = fine.shape[1]
        for row, a, wt in zip(rows[1:], alpha[1:], weights[1:]):
            shift = alpha[0] - a  # coarse start = fine start + shift (shift <= 0)
            aligned = torch.full_like(fine, float("inf"))
            # fine start p -> coarse start p + shift, valid in 0..P_c - 1
            p_lo = max(0, -shift)
            p_hi = min(n_p1, row.shape[1] - shift)
            if p_hi > p_lo:
                aligned[:, p_lo:p_hi] = row[:, p_lo + shift : p_hi + shift]
            total = total + wt * aligned
        return total
