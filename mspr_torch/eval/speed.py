"""The query's true speed relative to the reference, read off the ground truth."""

from __future__ import annotations

import torch


def ground_truth_speed(ground_truth: torch.Tensor, half_window: int = 5) -> torch.Tensor:
    """Reference frames per query frame, from the centres of the ground-truth sets.

    The centre of query frame q's set of correct reference frames moves along the
    reference as the query advances; its centred difference over ``half_window``
    frames on each side is the local speed. Meaningful for routes traversed once in
    order (the reference index grows along the route).

    Args:
        ground_truth: (Q, R) bool.
        half_window: frames on each side of the difference (>= 1).

    Returns:
        (Q,) float64 speeds; NaN where either end of the difference has no ground truth.
    """
    if ground_truth.ndim != 2 or ground_truth.dtype != torch.bool:
        raise ValueError(f"ground_truth must be a (Q, R) bool tensor, got {ground_truth.dtype} "
                         f"{tuple(ground_truth.shape)}")
    if half_window < 1:
        raise ValueError(f"half_window must be >= 1, got {half_window}")
    gt = ground_truth.cpu()
    n_q, n_r = gt.shape
    count = gt.sum(1).double()
    centre = (gt.double() @ torch.arange(n_r, dtype=torch.float64)) / count.clamp(min=1)
    centre = torch.where(count > 0, centre, torch.full_like(centre, float("nan")))
    q = torch.arange(n_q)
    lo, hi = (q - half_window).clamp(min=0), (q + half_window).clamp(max=n_q - 1)
    span = (hi - lo).double()
    speed = (centre[hi] - centre[lo]) / span.clamp(min=1)
    return torch.where(span > 0, speed, torch.full_like(speed, float("nan")))
