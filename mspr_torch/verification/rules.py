"""Combination rules: how the coarse scales' hypotheses decide the fine answer.

Every rule sees, for a chunk of query windows, each available scale's cost row over
all reference starts and each scale's own best start (Eq. 8), and returns the final
reference start and its confidence as a cost. Candidate ranges are those of
Algorithm 2 (Chen et al. 2016, §3.6, Eq. 9): a coarse scale S_c with best start P_c
admits fine starts in [P_c - m, P_c + S_c - S_1 + m], m = ``fine_margin``.

- :class:`PaperRule`: Algorithm 2 as written, the lowest fine cost among the
  candidates wins and is the confidence.
- :class:`CoherenceRule`: the earlier multi-scale papers' rule, the fine scale's own
  hypothesis is kept only when every coarser window overlaps it.
- :class:`FusedRule` (default): every scale's z-scored cost at the same alignment
  counts in the decision and in the confidence.
- :class:`AgreementFusedRule`: the fused rule with its confidence scaled by the
  fraction of coarse scales that agree (kept because it documents a result, see
  ``docs/design.md``).
"""

from __future__ import annotations

import math

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import torch

from mspr_torch.verification.hierarchy import HierarchyPolicy

Costs = tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class WindowChunk:
    """What a rule sees of a chunk of k query windows verified with C' scales.

    Attributes:
        rows: per available scale (k, R - S_s + 1) window costs (z-scored when the
            rule's :attr:`~CombinationRule.normalise_windows`), smallest scale first.
        hyp: (C', k) long each available scale's unrestricted best start.
        sizes: the C' available window lengths S, smallest first.
        alpha: their anchor offsets inside the window.
        all_sizes: the C window lengths of the whole hierarchy.
    """

    rows: list[torch.Tensor]
    hyp: torch.Tensor
    sizes: tuple[int, ...]
    alpha: tuple[int, ...]
    all_sizes: tuple[int, ...]


class CombinationRule:
    """Base of the combination rules.

    Args:
        fine_margin: frames added on both sides of each candidate range (the paper: 0);
            also the overlap tolerance of the coherence and agreement checks.
    """

    #: Name written to ``metrics.json`` (``mode``) and shown in tables.
    name: ClassVar[str] = ""
    #: Whether the scales' window cost rows are z-scored over reference starts first.
    normalise_windows: ClassVar[bool] = False

    def __init__(self, *, fine_margin: int = 2) -> None:
        if not isinstance(fine_margin, int) or isinstance(fine_margin, bool) or fine_margin < 0:
            raise ValueError(f"fine_margin must be a non-negative int (frames), got {fine_margin!r}")
        self.fine_margin = fine_margin

    def combine(self, chunk: WindowChunk, hierarchy: HierarchyPolicy) -> Costs:
        """Final start and confidence of a chunk of k windows from the C' scales available.

        Args:
            chunk: the windows' costs and hypotheses at every available scale.
            hierarchy: the partial-hierarchy policy (for confidence rescaling).

        Returns:
            start: (k,) long final reference start (-1 where none).
            cost: (k,) its confidence as a cost (+inf where none).
        """
        if len(chunk.sizes) == 1:  # Algorithm 1
            best, arg = chunk.rows[0].min(dim=1)
            return arg, best
        return self.verify(chunk, hierarchy)

    def verify(self, chunk: WindowChunk, hierarchy: HierarchyPolicy) -> Costs:
        """As :meth:`combine`, with at least one coarser scale available."""
        raise NotImplementedError

    def finalise(self, cost: torch.Tensor, n_scales: torch.Tensor, hierarchy: HierarchyPolicy) -> torch.Tensor:
        """Adjust all windows' confidences once every chunk is done (default: unchanged).

        Args:
            cost: (K,) confidences. n_scales: (K,) long scales each window used.
        """
        return cost

    def candidate_ranges(self, n_starts: int, hyp: torch.Tensor, sizes: Sequence[int]) -> torch.Tensor:
        """Which fine starts each coarse scale admits.

        Args:
            n_starts: P_1 = R - S_1 + 1 fine reference starts.
            hyp: (C', k) long best starts, the fine scale's first.
            sizes: the C' window lengths.

        Returns:
            (C' - 1, k, P_1) bool.
        """
        m, s1 = self.fine_margin, sizes[0]
        p1 = torch.arange(n_starts, device=hyp.device)
        lo = hyp[1:] - m  # [C, k]
        hi = hyp[1:] + torch.tensor([s - s1 + m for s in sizes[1:]], device=hyp.device)[:, None]
        return (p1[None, None] >= lo[..., None]) & (p1[None, None] <= hi[..., None])  # [C, k, P1]

    def candidate_union(self, n_starts: int, hyp: torch.Tensor, sizes: Sequence[int]) -> torch.Tensor:
        """The fine starts any coarse scale admits: ``candidate_ranges(...).any(0)``.

        Each range is an interval of starts, so the union is read off one running count
        of the ranges opened minus those closed, never building the (C' - 1, k, P_1) masks.

        Returns:
            (k, P_1) bool.
        """
        m, s1 = self.fine_margin, sizes[0]
        lo = hyp[1:] - m  # [C, k] first start admitted
        hi = hyp[1:] + torch.tensor([s - s1 + m + 1 for s in sizes[1:]], device=hyp.device)[:, None]  # past the last
        lo, hi = lo.clamp(0, n_starts), hi.clamp(0, n_starts)
        opened = (hi > lo).to(torch.int32)  # empty ranges open nothing
        count = torch.zeros(hyp.shape[1], n_starts + 1, dtype=torch.int32, device=hyp.device)
        count.scatter_add_(1, lo.t(), opened.t())
        count.scatter_add_(1, hi.t(), -opened.t())
        return count.cumsum(1, dtype=torch.int32)[:, :n_starts] > 0

    def candidate_minima(self, fine_cost: torch.Tensor, hyp: torch.Tensor, sizes: Sequence[int]) -> Costs:
        """The lowest fine cost within each coarse scale's candidate range, and its start.

        As ``torch.where(candidate_ranges(...), fine_cost, inf).min(dim=2)``, reading only the
        starts of each range (a few dozen) rather than masking all P_1 of them.

        Args:
            fine_cost: (k, P_1) the fine scale's costs. hyp, sizes: as :meth:`candidate_ranges`.

        Returns:
            start: (C' - 1, k) long the first start reaching the minimum (0 where the range
            holds no finite cost). cost: (C' - 1, k) that minimum (+inf: none).
        """
        m, s1 = self.fine_margin, sizes[0]
        n_starts = fine_cost.shape[1]
        widths = [s - s1 + 2 * m + 1 for s in sizes[1:]]  # starts in each scale's range
        offset = torch.arange(max(widths), device=hyp.device)  # [L]
        lo = hyp[1:] - m  # [C, k]
        at = lo[..., None] + offset  # [C, k, L] the starts of each range
        inside = (at >= 0) & (at < n_starts) & (offset < torch.tensor(widths, device=hyp.device)[:, None, None])
        k = hyp.shape[1]
        index = at.clamp(0, n_starts - 1).transpose(0, 1).reshape(k, -1)  # [k, C L]
        costs = fine_cost.gather(1, index).reshape(k, len(widths), -1).transpose(0, 1)  # [C, k, L]
        costs = torch.where(inside, costs, torch.full_like(costs, float("inf")))
        cand_cost, j = costs.min(dim=2)  # the first position on ties: the lowest start
        cand_start = torch.where(torch.isfinite(cand_cost), lo + j, torch.zeros_like(j))
        return cand_start, cand_cost

    def __repr__(self) -> str:
        return f"{type(self).__name__}(fine_margin={self.fine_margin})"


class PaperRule(CombinationRule):
    """Algorithm 2 / Eq. 9: the lowest fine cost among the coarse scales' candidate ranges.

    Args:
        fine_margin: frames added to each candidate range (the paper: 0).
    """

    name = "paper"

    def __init__(self, *, fine_margin: int = 0) -> None:
        super().__init__(fine_margin=fine_margin)

    def verify(self, chunk: WindowChunk, hierarchy: HierarchyPolicy) -> Costs:
        cand_start, cand_cost = self.candidate_minima(chunk.rows[0], chunk.hyp, chunk.sizes)  # [C, k]
        best_c = cand_cost.argmin(dim=0)  # lowest fine cost; ties -> finer coarse scale
        return (
            cand_start.gather(0, best_c[None]).squeeze(0),
            cand_cost.gather(0, best_c[None]).squeeze(0),
        )


class CoherenceRule(CombinationRule):
    """Keep the fine hypothesis only when every coarser window overlaps it.

    Rejected windows get no answer (index -1, cost +inf): they count as missed, never
    as false positives.

    Args:
        fine_margin: overlap tolerance in frames.
    """

    name = "coherence"

    def verify(self, chunk: WindowChunk, hierarchy: HierarchyPolicy) -> Costs:
        hyp, sizes = chunk.hyp, chunk.sizes
        p = hyp[0]
        ok = overlaps(p, sizes[0], hyp[1:], sizes[1:], self.fine_margin).all(0)
        best = chunk.rows[0].gather(1, p[:, None]).squeeze(1)
        return torch.where(ok, p, -1), torch.where(ok, best, torch.full_like(best, float("inf")))


class FusedRule(CombinationRule):
    """Weighted mean of every scale's z-scored window cost at the same alignment.

    Each scale's cost row is z-scored over all reference starts (comparable across
    scales and heads). A fine start p is scored by the weighted mean over scales of
    their z-scored costs at the same alignment (scale S_c's reference start
    p + a_1 - a_c, a_s the anchor offsets); the answer is the lowest score among the
    candidate ranges (``restrict``) or among all starts, and that score is the
    confidence. Longer windows carry more evidence, hence weights S^e (default e = 1).

    Args:
        fine_margin: frames added to each candidate range. With ``"end"`` anchors the
            fine window's aligned position is the top of the paper's range, so a
            margin of a couple of frames keeps one-frame offsets reachable.
        restrict: search only the coarse candidate ranges (True) or all starts.
        length_exponent: e of the scale weights S^e: 0 equal, 0.5 sqrt S, 1 S.
        position_frames: 0: the answer is the fused score's best start. r > 0: the
            scales of at most ``position_max_window`` frames re-pick the start within
            r frames of it (their own fused score; the confidence stays the fused score
            of all scales, read at the start picked). A window matched at a speed a few
            per cent off fits best with its middle on the true path, so its end, the
            answer, is off by about S/2 times the speed error: frames for a 96-frame
            window, a fraction of one for a short one.
        position_max_window: the longest window (frames) that places the answer.
    """

    name = "fused"
    normalise_windows = True

    def __init__(self, *, fine_margin: int = 2, restrict: bool = True, length_exponent: float = 1.0,
                 position_frames: int = 0, position_max_window: int = 24) -> None:
        super().__init__(fine_margin=fine_margin)
        if not 0.0 <= float(length_exponent) <= 4.0:
            raise ValueError(f"length_exponent must be in [0, 4], got {length_exponent!r}")
        if int(position_frames) < 0 or int(position_frames) != position_frames:
            raise ValueError(f"position_frames must be an integer >= 0, got {position_frames!r}")
        if int(position_max_window) < 1:
            raise ValueError(f"position_max_window must be >= 1 frame, got {position_max_window!r}")
        self.restrict = bool(restrict)
        self.length_exponent = float(length_exponent)
        self.position_frames = int(position_frames)
        self.position_max_window = int(position_max_window)

    def raw_weights(self, sizes: Sequence[int]) -> list[float]:
        """Unnormalised weight S^e of each scale."""
        return [float(s) ** self.length_exponent for s in sizes]

    def weights(self, sizes: Sequence[int]) -> list[float]:
        """Weights of the given scales, summing to 1."""
        w = self.raw_weights(sizes)
        total = sum(w)
        return [v / total for v in w]

    def combine(self, chunk: WindowChunk, hierarchy: HierarchyPolicy) -> Costs:
        if len(chunk.sizes) == 1:  # Algorithm 1 on z-scored costs
            best, arg = chunk.rows[0].min(dim=1)
            return arg, self.calibrate(best, arg, chunk, [1.0], hierarchy)
        return self.verify(chunk, hierarchy)

    def verify(self, chunk: WindowChunk, hierarchy: HierarchyPolicy) -> Costs:
        weights = self.weights(chunk.sizes)
        fused = fused_scores(chunk.rows, chunk.alpha, weights)  # [k, P1]
        if self.restrict:
            fused.masked_fill_(~self.candidate_union(fused.shape[1], chunk.hyp, chunk.sizes), float("inf"))
        best, arg = fused.min(dim=1)
        if self.position_frames:
            arg, best = self._placed_by_short_windows(fused, best, arg, chunk, weights)
        best = self.calibrate(best, arg, chunk, weights, hierarchy)
        return torch.where(torch.isfinite(best), arg, -1), best

    def _placed_by_short_windows(
        self,
        fused: torch.Tensor,
        best: torch.Tensor,
        arg: torch.Tensor,
        chunk: WindowChunk,
        weights: Sequence[float],
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The answers re-placed within ``position_frames`` of ``arg`` by the short scales.

        Args:
            fused: (k, P1) fused scores of all scales (+inf outside the searched starts).
            best: (k,) their minima at ``arg`` (k,) long.
            chunk: the windows.  weights: the scales' weights, summing to 1.

        Returns:
            ((k,) long starts, (k,) the fused scores there), unchanged where no scale is
            short or every scale is.
        """
        short = [i for i, s in enumerate(chunk.sizes) if s <= self.position_max_window]
        if not short or len(short) == len(chunk.sizes):
            return arg, best
        total = sum(weights[i] for i in short)
        placing = fused_scores([chunk.rows[i] for i in short], [chunk.alpha[i] for i in short],
                               [weights[i] / total for i in short])  # (k, P1)
        starts = torch.arange(fused.shape[1], device=fused.device)
        near = (starts[None] - arg[:, None]).abs() <= self.position_frames  # (k, P1)
        placing = torch.where(near & torch.isfinite(fused), placing, torch.full_like(placing, float("inf")))
        moved = placing.argmin(dim=1)
        found = torch.isfinite(best)  # rows without an answer stay as they are
        arg = torch.where(found, moved, arg)
        return arg, torch.where(found, fused.gather(1, arg[:, None]).squeeze(1), best)

    def calibrate(
        self,
        best: torch.Tensor,
        arg: torch.Tensor,
        chunk: WindowChunk,
        weights: Sequence[float],
        hierarchy: HierarchyPolicy,
    ) -> torch.Tensor:
        """Confidence of the answers: the fused score, rescaled for partial hierarchies.

        Args:
            best: (k,) fused scores of the answers. arg: (k,) long their fine starts.
            chunk: the windows (their scales' own best starts and sizes).
            weights: the available scales' weights, summing to 1.
            hierarchy: the partial-hierarchy policy.

        Returns:
            (k,) confidences as costs.
        """
        factor = hierarchy.factor(weights, self.raw_weights(chunk.all_sizes))
        return best if factor is None else best * factor

    def finalise(self, cost, n_scales, hierarchy) -> torch.Tensor:
        return hierarchy.finalise(cost, n_scales)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(fine_margin={self.fine_margin}, restrict={self.restrict}, "
                f"length_exponent={self.length_exponent}, position_frames={self.position_frames}, "
                f"position_max_window={self.position_max_window})")


class AgreementFusedRule(FusedRule):
    """The fused rule, its confidence times the fraction of agreeing coarse scales.

    A coarse scale agrees when its own hypothesis overlaps the answer within
    ``fine_margin``; absent scales (partial hierarchies) do not agree.
    """

    def calibrate(self, best, arg, chunk, weights, hierarchy) -> torch.Tensor:
        best = super().calibrate(best, arg, chunk, weights, hierarchy)
        if len(chunk.all_sizes) > 1:
            sizes = chunk.sizes
            agree = overlaps(arg, sizes[0], chunk.hyp[1:], sizes[1:], self.fine_margin).sum(0)  # (k,)
            best = best * (agree.to(best.dtype) / (len(chunk.all_sizes) - 1))
        return best


def fused_scores(rows: list[torch.Tensor], alpha: Sequence[int], weights: Sequence[float]) -> torch.Tensor:
    """Weighted mean over scales of z-scored window costs at the alignment of each fine start.

    Args:
        rows: per scale (k, R - S_s + 1) z-scored costs, smallest scale first.
        alpha: anchor offsets. weights: per scale, summing to 1.

    Returns:
        (k, R - S_1 + 1) fused scores; +inf where a scale's aligned window leaves the
        reference.
    """
    fine = rows[0]
    total = fine * weights[0]
    n_p1 = fine.shape[1]
    for row, a, wt in zip(rows[1:], alpha[1:], weights[1:]):
        shift = alpha[0] - a  # coarse start = fine start + shift (shift <= 0)
        # fine start p -> coarse start p + shift, valid in 0..P_c - 1; outside, the
        # coarse cost is +inf (wt * inf added, as a scalar)
        p_lo = max(0, -shift)
        p_hi = max(p_lo, min(n_p1, row.shape[1] - shift))
        if p_hi > p_lo:
            total[:, p_lo:p_hi] += row[:, p_lo + shift : p_hi + shift] * wt
        if p_lo > 0:
            total[:, :p_lo] += wt * math.inf
        if p_hi < n_p1:
            total[:, p_hi:] += wt * math.inf
    return total


def overlaps(
    start: torch.Tensor, size: int, coarse_start: torch.Tensor, coarse_sizes: Sequence[int], margin: int
) -> torch.Tensor:
    """Whether a fine window overlaps each coarse scale's window (within ``margin`` frames).

    Args:
        start: (k,) long fine reference starts. size: S_1.
        coarse_start: (C, k) long coarse reference starts. coarse_sizes: their S_c.
        margin: overlap tolerance in frames.

    Returns:
        (C, k) bool.
    """
    s_c = torch.tensor(list(coarse_sizes), dtype=torch.long, device=start.device)[:, None]  # [C, 1]
    return (start[None] - margin < coarse_start + s_c) & (coarse_start < start[None] + size + margin)
