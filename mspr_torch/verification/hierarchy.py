"""Partial hierarchies: which query windows are verified, and with how many scales.

All scales share the query windows' anchor frames. Near the ends of the query
traverse the longest windows do not fit around an anchor (with ``"end"`` anchors and
scales 6..96, the first 95 frames). A hierarchy policy says what happens there:

- :class:`FullHierarchy` answers only where every scale's window fits (Algorithm 2
  of Chen et al. 2016 as written);
- :class:`PartialHierarchy` verifies each fine window with the scales that do fit,
  always the C' smallest of the C scales, down to the fine scale alone (Algorithm 1).

A confidence that is a weighted mean over the available scales (the fused rule's)
means something else over C' < C scales than over all of them, and one threshold
sweep ranks both, so :class:`PartialHierarchy` takes a :class:`PartialConfidence`
that makes them comparable. Measurements of each: ``docs/design.md``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mspr_torch.matching import zscore_rows


class PartialConfidence:
    """How a weighted-mean confidence over C' < C scales is made comparable with full ones.

    The base class leaves it unchanged: the weighted mean over the C' scales with the
    weights renormalised to sum to one.
    """

    def factor(self, weights: Sequence[float], full_weights: Sequence[float]) -> float:
        """Factor on the renormalised mean of a window verified with C' scales.

        Args:
            weights: the C' available scales' weights, summing to 1.
            full_weights: the C scales' unnormalised weights, smallest scale first.
        """
        return 1.0

    def finalise(self, cost: torch.Tensor, n_scales: torch.Tensor) -> torch.Tensor:
        """Adjust all windows' final confidences at once.

        Args:
            cost: (K,) per-window confidences as costs (+inf: no answer).
            n_scales: (K,) long number of scales each window was verified with.

        Returns:
            (K,) confidences.
        """
        return cost


class RenormalisedMean(PartialConfidence):
    """The weighted mean over the available scales as it is (weights renormalised)."""


class AbsentScalesAsZero(PartialConfidence):
    """Each absent scale counts as z = 0, the value of a scale that carries no evidence.

    The mean is multiplied by the available share of the full weights, so windows with
    less evidence are less confident (the default).
    """

    def factor(self, weights: Sequence[float], full_weights: Sequence[float]) -> float:
        return sum(full_weights[: len(weights)]) / sum(full_weights)


class StoufferZ(PartialConfidence):
    """The mean divided by sqrt(sum w^2), i.e. Stouffer's combined z: sum w z / sqrt(sum w^2)."""

    def factor(self, weights: Sequence[float], full_weights: Sequence[float]) -> float:
        return 1.0 / sum(w * w for w in weights) ** 0.5


class GroupZScore(PartialConfidence):
    """The final confidences z-scored within each group of windows with the same C'."""

    def finalise(self, cost: torch.Tensor, n_scales: torch.Tensor) -> torch.Tensor:
        out = cost.clone()
        for g in torch.unique(n_scales).tolist():
            sel = (n_scales == g) & torch.isfinite(cost)
            if sel.any():
                out[sel] = zscore_rows(cost[sel], statistics="torch")
        return out


class FullHierarchy:
    """Answer only the windows around which every scale's window fits (Algorithm 2)."""

    partial = False

    def scale_counts(self, n_scales: int) -> list[int]:
        """The numbers of scales C' with which windows are verified: only C."""
        return [n_scales]

    def factor(self, weights: Sequence[float], full_weights: Sequence[float]) -> float | None:
        """No rescaling: every answered window has all scales (None: leave as is)."""
        return None

    def finalise(self, cost: torch.Tensor, n_scales: torch.Tensor) -> torch.Tensor:
        return cost

    def __repr__(self) -> str:
        return "FullHierarchy()"


class PartialHierarchy:
    """Verify every fine window with the scales whose windows fit around its anchor.

    Args:
        confidence: how the weighted-mean confidence of a window with fewer scales is
            made comparable with full ones (default :class:`AbsentScalesAsZero`).
    """

    partial = True

    def __init__(self, confidence: PartialConfidence | None = None) -> None:
        if confidence is not None and not isinstance(confidence, PartialConfidence):
            raise TypeError(
                f"confidence must be a PartialConfidence (e.g. AbsentScalesAsZero()), got {confidence!r}"
            )
        self.confidence = confidence if confidence is not None else AbsentScalesAsZero()

    def scale_counts(self, n_scales: int) -> list[int]:
        """The numbers of scales C' with which windows are verified: 1 .. C."""
        return list(range(1, n_scales + 1))

    def factor(self, weights: Sequence[float], full_weights: Sequence[float]) -> float | None:
        return self.confidence.factor(weights, full_weights)

    def finalise(self, cost: torch.Tensor, n_scales: torch.Tensor) -> torch.Tensor:
        return self.confidence.finalise(cost, n_scales)

    def __repr__(self) -> str:
        return f"PartialHierarchy(confidence={type(self.confidence).__name__}())"


HierarchyPolicy = FullHierarchy | PartialHierarchy
