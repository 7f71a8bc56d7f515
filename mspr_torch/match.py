"""The one result type every matcher returns: one hypothesis per query frame."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Match:
    """At most one hypothesis per query frame.

    Attributes:
        index: (Q,) long, matched reference frame; -1 where the method gives no answer
            (e.g. query frames without a full window). Unanswered frames count as missed.
        cost: (Q,) float, confidence as a cost (lower = more confident); +inf where no answer.
        ranked: optional (Q, K) long, the K best reference frames in order (for recall@K);
            -1 padded.
        speed: optional (Q,) float64, the speed each answer was matched at: reference
            frames per query frame (1 = equal speed), NaN where no answer; None for
            methods without a notion of speed (single frames).
    """

    index: torch.Tensor
    cost: torch.Tensor
    ranked: torch.Tensor | None = None
    speed: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.index.ndim != 1 or self.cost.shape != self.index.shape:
            raise ValueError(
                f"Match: index and cost must both be (Q,), got {tuple(self.index.shape)} "
                f"and {tuple(self.cost.shape)}"
            )
        if self.ranked is not None and (
            self.ranked.ndim != 2 or self.ranked.shape[0] != self.index.shape[0]
        ):
            raise ValueError(
                f"Match: ranked must be (Q, K) with Q={self.index.shape[0]}, "
                f"got {tuple(self.ranked.shape)}"
            )
        if self.speed is not None and self.speed.shape != self.index.shape:
            raise ValueError(
                f"Match: speed must be (Q,) with Q={self.index.shape[0]}, got {tuple(self.speed.shape)}"
            )

    @property
    def answered(self) -> torch.Tensor:
        """(Q,) bool: query frames that got a hypothesis."""
        return self.index >= 0

    def cpu(self) -> "Match":
        return Match(
            self.index.cpu(),
            self.cost.cpu(),
            None if self.ranked is None else self.ranked.cpu(),
            None if self.speed is None else self.speed.cpu(),
        )
