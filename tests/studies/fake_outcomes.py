"""Per-query outcomes with a known accuracy and confidence, for the study tests."""

from __future__ import annotations

import torch

from mspr_torch.studies import QueryOutcomes


def synthetic_outcomes(n: int, p_correct: float, separation: float, seed: int) -> QueryOutcomes:
    """Per-query outcomes: correct frames cost U(0, 1), wrong ones U(1 - sep, 2 - sep)."""
    gen = torch.Generator().manual_seed(seed)
    correct = torch.rand(n, generator=gen) < p_correct
    cost = torch.rand(n, generator=gen, dtype=torch.float64)
    cost = torch.where(correct, cost, cost + 1 - separation)
    return QueryOutcomes(cost, correct, torch.ones(n, dtype=torch.bool))


def worse_copy(o: QueryOutcomes, flip: float, seed: int) -> QueryOutcomes:
    """The same frames with a fraction ``flip`` of the correct ones made wrong and confident."""
    gen = torch.Generator().manual_seed(seed)
    lose = o.correct & (torch.rand(o.n_queries, generator=gen) < flip)
    cost = torch.where(
        lose, torch.rand(o.n_queries, generator=gen, dtype=torch.float64) * 0.5, o.cost
    )
    return QueryOutcomes(cost, o.correct & ~lose, o.has_ground_truth)
