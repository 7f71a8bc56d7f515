"""Coarse-to-fine multi-scale verification (Chen et al. 2016, §3.6, Algorithm 2, Eq. 9).

All scales share the query windows' anchor frames: for each query window of the
smallest scale S_1, every scale S_c takes the window of S_c frames with the same
anchor (its last frame for ``anchor="end"``, its middle for ``"center"``).

Partial hierarchies (``partial=True``, default). Near the ends of the query traverse
the longest windows do not fit around the anchor (with ``"end"`` anchors and scales
6..96 the first 95 frames). Algorithm 2 as written (``partial=False``) gives those
frames no answer, which caps recall at (Q - S_C + 1) / Q (0.52 on a 200-frame route)
and below the longest single window. With ``partial`` a fine window is verified with
the scales that do fit (always the C' smallest, since both window bounds grow with S),
down to the fine scale alone (Algorithm 1). Every rule below then uses only those
scales. For "fused" the weighted mean runs over the C' scales (weights renormalised),
but a mean over fewer, shorter scales is a different confidence from one over all of
them, and one threshold sweep mixes both, so ``partial_confidence`` rescales it:
"absent_zero" (default) counts each absent scale as z = 0, the value of a scale that
carries no evidence, i.e. multiplies the mean by the available share of the full
weights, so windows with less evidence are less confident; "mean" leaves it;
"stouffer" divides by sqrt(sum w^2) (Stouffer's combined z); "group_zscore"
standardises the final scores within each group of windows with the same C'.

Measured with the pipeline (``train.py trainer.max_epochs=5``, learned heads, scales
6..96, end anchors; R@100P / AUC of ``multi_scale``; single_scale_best in brackets):

    pair (features)                 strict        mean          absent_zero   group_zscore
    GP day_left->day_right (pixels) 0.525/0.525   0.810/0.938   0.810/0.937   0.365/0.929   [0.410/0.812 S24]
    GP day_right->night (pixels)    0.040/0.087   0.040/0.079   0.040/0.087   0.000/0.054   [0.095/0.133 S24]
    GP day_right->night (gist)      0.525/0.525   0.975/0.975   0.975/0.975   0.975/0.975   [0.780/0.848 S24]
    Corridor (pixels)               0.144/0.144   0.955/0.955   0.955/0.955   0.955/0.955   [0.477/0.760 S12]
    synthetic demo (10 epochs)      0.755/0.806   0.611/0.844   0.755/0.849   0.000/0.742   [0.750/0.791 S96]

"stouffer" (0.673/0.846 on the demo) lies between "mean" and "absent_zero". Per-group
z-scoring loses R@100P: it gives the few, less reliable early windows the same spread
of confidences as the full ones, so their errors reach the top of the ranking.
"mean" lets the fine-scale-only windows' confident errors in first on the demo route;
"absent_zero" keeps the strict R@100P there and is never worse elsewhere.
``confidence="agreement"`` (with "absent_zero") gave 0.810/0.937, 0.050/0.095,
0.975/0.975, 0.955/0.955 and 0.657/0.847: two more frames on the nearly blind night
pixels but 0.1 less R@100P on the demo, so the plain fused score stays the default.
With ``partial`` "paper" rose from 0.000/0.302 to 0.020/0.551 (GP day) and "coherence"
from 0.000/0.253 to 0.020/0.442; both stay far below "fused".

Three combination rules (``mode``):

``"paper"`` -- Algorithm 2. Every coarser scale S_c matches its window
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

from collections.abc import Sequence
from dataclasses import dataclass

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
PARTIAL_CONFIDENCES = ("mean", "stouffer", "absent_zero", "group_zscore")
CONFIDENCES = ("fused", "agreement")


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
        partial: verify a fine window with the coarser scales whose window fits around
            its anchor (True), or answer only where every scale fits (False, Algorithm 2
            as written).
        partial_confidence: "fused" with ``partial`` only: how the fused score of a
            window with C' < C scales is made comparable with full ones: "absent_zero"
            (absent scales count as z = 0 under the full weights), "mean" (the weighted
            mean over the C' scales, weights renormalised), "stouffer" (that mean
            divided by sqrt(sum w^2), i.e. sum w z / sqrt(sum w^2)) or "group_zscore"
            (the final scores z-scored within each group of windows with the same C').
        confidence: "fused" only: "fused" (the fused score) or "agreement" (the fused
            score times the fraction of the C - 1 coarser scales whose own hypothesis
            overlaps the answer within ``fine_margin``; absent scales do not agree).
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
        partial: bool = True,
        partial_confidence: str = "absent_zero",
        confidence: str = "fused",
        matcher: SequenceMatcher | None = None,
    ) -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if not isinstance(fine_margin, int) or fine_margin < 0:
            raise ValueError(
                f"fine_margin must be a non-negative int (frames), got {fine_margin!r}"
            )
        self.mode = mode
        self.fine_margin = fine_margin
        self.restrict = bool(restrict)
        if scale_weights not in WEIGHTINGS:
            raise ValueError(f"scale_weights must be one of {WEIGHTINGS}, got {scale_weights!r}")
        self.scale_weights = scale_weights
        if partial_confidence not in PARTIAL_CONFIDENCES:
            raise ValueError(
                f"partial_confidence must be one of {PARTIAL_CONFIDENCES}, got {partial_confidence!r}"
            )
        if confidence not in CONFIDENCES:
            raise ValueError(f"confidence must be one of {CONFIDENCES}, got {confidence!r}")
        self.partial = bool(partial)
        self.partial_confidence = partial_confidence
        self.confidence = confidence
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
            if (s.n_query, s.n_ref) != (
                first.n_query,
                first.n_ref,
            ) or s.query.device != first.query.device:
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
        # Scales whose window fits around each anchor. A window of S frames fits when
        # anchor >= alpha(S) and anchor + S - alpha(S) <= Q; both bounds grow with S
        # for either anchor, so the scales that fit are always the n smallest.
        n_avail = torch.zeros_like(anchors)
        for s, a in zip(scales, alpha):
            w = anchors - a
            n_avail += ((w >= 0) & (w + s.size <= n_q)).long()
        n_win = anchors.numel()
        inf = float("inf")
        # Per-scale hypotheses (unrestricted argmin) and the final choice, per window.
        hyp_start = torch.full((len(scales), n_win), -1, dtype=torch.long, device=dev)
        hyp_cost = torch.full((len(scales), n_win), inf, dtype=dtype, device=dev)
        hyp_head = torch.zeros((len(scales), n_win), dtype=torch.long, device=dev)
        final_start = torch.full((n_win,), -1, dtype=torch.long, device=dev)
        final_cost = torch.full((n_win,), inf, dtype=dtype, device=dev)
        per_chunk = mt.windows_per_chunk()
        sizes = [s.size for s in scales]
        groups = range(1, len(scales) + 1) if self.partial else [len(scales)]
        for n_sc in groups:
            todo = torch.nonzero(n_avail == n_sc).squeeze(1)
            sub, sub_alpha = scales[:n_sc], alpha[:n_sc]
            for c0 in range(0, todo.numel(), per_chunk):
                win = todo[c0 : c0 + per_chunk]  # (k,) window indices
                anc = anchors[win]
                rows = []  # per available scale (k, P_s) costs
                for si, (s, a) in enumerate(zip(sub, sub_alpha)):
                    cost, choice = mt.window_costs(
                        s, anc - a, normalise_windows=self.mode == "fused"
                    )
                    best, arg = cost.min(dim=1)
                    hyp_start[si, win] = arg
                    hyp_cost[si, win] = best
                    hyp_head[si, win] = choice.gather(1, arg[:, None]).squeeze(1)
                    rows.append(cost)
                start, conf = self._combine(rows, hyp_start[:n_sc, win], sub, sub_alpha, sizes)
                final_start[win], final_cost[win] = start, conf
        if self.partial and self.mode == "fused" and self.partial_confidence == "group_zscore":
            final_cost = _zscore_groups(final_cost, n_avail)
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

    def _combine(
        self,
        rows: list[torch.Tensor],
        hyp: torch.Tensor,
        scales: list[ScaleEmbeddings],
        alpha: list[int],
        all_sizes: list[int],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Final start and confidence of a chunk of windows from the scales available to it.

        Args:
            rows: per available scale (k, R - S_s + 1) window costs (z-scored for "fused").
            hyp: (C', k) long each available scale's unrestricted best start.
            scales, alpha: the available scales (smallest first) and anchor offsets.
            all_sizes: window lengths of the whole hierarchy, smallest first.

        Returns:
            start: (k,) long final reference start (-1 where none).
            cost: (k,) its confidence as a cost (+inf where none).
        """
        inf = float("inf")
        s1, fine_cost = scales[0].size, rows[0]
        if len(scales) == 1:  # Algorithm 1 (z-scored for "fused")
            best, arg = fine_cost.min(dim=1)
            if self.mode == "fused":
                best = self._calibrate(best, arg, hyp, scales, all_sizes, [1.0])
            return arg, best
        m = self.fine_margin
        p1 = torch.arange(fine_cost.shape[1], device=fine_cost.device)  # fine reference starts
        # Candidate ranges of the coarse scales: [P_c - m, P_c + S_c - S_1 + m].
        lo = hyp[1:] - m  # [C, k]
        hi = (
            hyp[1:]
            + torch.tensor([s.size - s1 + m for s in scales[1:]], device=hyp.device)[:, None]
        )
        in_range = (p1[None, None] >= lo[..., None]) & (p1[None, None] <= hi[..., None])  # [C,k,P1]
        if self.mode == "paper":
            masked = torch.where(in_range, fine_cost[None], torch.full_like(fine_cost[None], inf))
            cand_cost, cand_start = masked.min(dim=2)  # [C, k]
            best_c = cand_cost.argmin(dim=0)  # lowest fine cost; ties -> finer coarse scale
            return (
                cand_start.gather(0, best_c[None]).squeeze(0),
                cand_cost.gather(0, best_c[None]).squeeze(0),
            )
        if self.mode == "coherence":
            p = hyp[0]
            ok = _overlaps(p, s1, hyp[1:], [s.size for s in scales[1:]], m).all(0)
            best = fine_cost.gather(1, p[:, None]).squeeze(1)
            return torch.where(ok, p, -1), torch.where(ok, best, torch.full_like(best, inf))
        weights = self._weights(scales)
        fused = self._fused_scores(rows, scales, alpha, weights)  # [k, P1]
        if self.restrict:
            fused = torch.where(in_range.any(0), fused, torch.full_like(fused, inf))
        best, arg = fused.min(dim=1)
        best = self._calibrate(best, arg, hyp, scales, all_sizes, weights)
        return torch.where(torch.isfinite(best), arg, -1), best

    def _calibrate(
        self,
        best: torch.Tensor,
        arg: torch.Tensor,
        hyp: torch.Tensor,
        scales: list[ScaleEmbeddings],
        all_sizes: list[int],
        weights: list[float],
    ) -> torch.Tensor:
        """ "fused" confidence of the answers: partial-hierarchy factor, then agreement.

        Args:
            best: (k,) fused scores of the answers. arg: (k,) long their fine starts.
            hyp: (C', k) long the available scales' own best starts.
            scales: the C' available scales. all_sizes: the C sizes of the hierarchy.
            weights: the available scales' weights, summing to 1.

        Returns:
            (k,) confidences as costs.
        """
        if self.partial:
            best = best * self._confidence_scale(weights, all_sizes)
        if self.confidence == "agreement" and len(all_sizes) > 1:
            coarse = [s.size for s in scales[1:]]
            agree = _overlaps(arg, scales[0].size, hyp[1:], coarse, self.fine_margin).sum(0)  # (k,)
            best = best * (agree.to(best.dtype) / (len(all_sizes) - 1))
        return best

    def _confidence_scale(self, weights: list[float], all_sizes: list[int]) -> float:
        """Factor on the renormalised fused mean of windows with the C' smallest of C scales.

        Args:
            weights: the C' available scales' weights, summing to 1.
            all_sizes: the C window lengths of the hierarchy, smallest first.
        """
        if self.partial_confidence == "stouffer":
            return 1.0 / sum(w * w for w in weights) ** 0.5
        if self.partial_confidence == "absent_zero":
            full = _raw_weights(all_sizes, self.scale_weights)
            return sum(full[: len(weights)]) / sum(full)
        return 1.0

    def _weights(self, scales: list[ScaleEmbeddings]) -> list[float]:
        w = _raw_weights([s.size for s in scales], self.scale_weights)
        total = sum(w)
        return [v / total for v in w]

    @staticmethod
    def _fused_scores(
        rows: list[torch.Tensor],
        scales: list[ScaleEmbeddings],
        alpha: list[int],
        weights: list[float],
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


def _raw_weights(sizes: list[int], weighting: str) -> list[float]:
    """Unnormalised weight of each scale: 1, sqrt S or S."""
    if weighting == "equal":
        return [1.0 for _ in sizes]
    if weighting == "sqrt_length":
        return [float(s) ** 0.5 for s in sizes]
    return [float(s) for s in sizes]


def _overlaps(
    start: torch.Tensor, size: int, coarse_start: torch.Tensor, coarse_sizes: list[int], margin: int
) -> torch.Tensor:
    """Whether a fine window overlaps each coarse scale's window (within ``margin`` frames).

    Args:
        start: (k,) long fine reference starts. size: S_1.
        coarse_start: (C, k) long coarse reference starts. coarse_sizes: their S_c.
        margin: overlap tolerance in frames.

    Returns:
        (C, k) bool.
    """
    s_c = torch.tensor(coarse_sizes, dtype=torch.long, device=start.device)[:, None]  # [C, 1]
    return (start[None] - margin < coarse_start + s_c) & (
        coarse_start < start[None] + size + margin
    )


def _zscore_groups(cost: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """Z-score the finite costs within each group of windows (+inf stays +inf).

    Args:
        cost: (K,) per-window confidences. group: (K,) long group labels.

    Returns:
        (K,) costs, each group's finite entries at mean 0 and unit std (a group with a
        single finite entry is set to 0).
    """
    out = cost.clone()
    for g in torch.unique(group).tolist():
        sel = (group == g) & torch.isfinite(cost)
        if sel.any():
            v = cost[sel]
            out[sel] = (v - v.mean()) / v.std(unbiased=False).clamp_min(1e-8)
    return out
