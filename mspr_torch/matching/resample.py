"""Resampling traverses to uniform distance steps, so that sequences stay on the diagonal.

When both traverses carry positions or odometry (``Route.distance_along_m()``), a
query driven at another speed still lies on the diagonal once both are indexed by
distance rather than by frame: pick the nearest frame at every ``step_m`` metres,
match in that resampled index space, and map the answers back to original frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mspr_torch.match import Match


@dataclass(frozen=True)
class ResampledTraverse:
    """Index maps between original frames and uniform distance steps.

    Attributes:
        frames: (N',) long, original frame shown at each distance step (index into the
            traverse's features/embeddings: ``emb[..., frames, :]``).
        step_of_frame: (N,) long, the distance step nearest to each original frame.
        step_m: the step in metres.
    """

    frames: torch.Tensor
    step_of_frame: torch.Tensor
    step_m: float


def resample_by_distance(
    distance_m: np.ndarray | torch.Tensor, step_m: float, *, causal: bool = False
) -> ResampledTraverse:
    """Nearest frame at every ``step_m`` metres along a traverse.

    Args:
        distance_m: (N,) non-decreasing distance travelled in metres.
        step_m: resampling step in metres (> 0).
        causal: for a query driven online: each step shows the frame at which it is
            reached (the first at or after it), and each frame takes the last step at or
            before it, so no frame's answer waits for a later frame (the nearest frame
            may be the next one).

    Returns:
        ResampledTraverse with N' = floor(total / step_m) + 1 steps.
    """
    dist = torch.as_tensor(np.asarray(distance_m, dtype=np.float64))
    if dist.ndim != 1 or dist.numel() == 0:
        raise ValueError(f"distance_m must be a non-empty (N,) array, got {tuple(dist.shape)}")
    if not step_m > 0:
        raise ValueError(f"step_m must be > 0 metres, got {step_m}")
    if bool((dist[1:] < dist[:-1]).any()):
        raise ValueError("distance_m must be non-decreasing (distance travelled along the route)")
    dist = dist - dist[0]
    n_steps = int(torch.floor(dist[-1] / step_m).item()) + 1
    grid = torch.arange(n_steps, dtype=torch.float64) * step_m
    if causal:
        # a frame within rounding of a step has reached it (a position summed from speeds
        # lands on 3.9999999999999996 where the product gives 4.0)
        tol = 1e-9 * step_m
        frames = torch.searchsorted(dist, grid - tol)  # first frame with dist >= grid; grid <= dist[-1]
        step_of_frame = (torch.searchsorted(grid, dist + tol, right=True) - 1).clamp(max=n_steps - 1)
    else:
        frames = _nearest(dist, grid)
        step_of_frame = _nearest(grid, dist)
    return ResampledTraverse(frames=frames, step_of_frame=step_of_frame, step_m=float(step_m))


def _nearest(sorted_values: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Index of the nearest element of ``sorted_values`` to each x (ties: the earlier)."""
    hi = torch.searchsorted(sorted_values, x).clamp(max=sorted_values.numel() - 1)
    lo = (hi - 1).clamp(min=0)
    take_lo = (x - sorted_values[lo]).abs() <= (sorted_values[hi] - x).abs()
    return torch.where(take_lo, lo, hi)


def match_to_frames(
    match: Match, query: ResampledTraverse, ref: ResampledTraverse | None
) -> Match:
    """Map a match made in resampled index space back to original frames.

    Each original query frame takes the answer of its nearest query step; the answer's
    reference step becomes the reference frame shown at that step.

    Args:
        match: Match over the Q' query steps, indices into the R' reference steps.
        query: the query traverse's ResampledTraverse (Q' steps, Q frames).
        ref: the reference traverse's ResampledTraverse, or None when the reference
            was matched frame by frame (its indices stay as they are).

    Returns:
        Match over the Q original query frames, indices into original reference frames.
    """
    if match.index.numel() != query.frames.numel():
        raise ValueError(
            f"match has {match.index.numel()} query entries but the query resampling has "
            f"{query.frames.numel()} steps"
        )
    dev = match.index.device
    steps = query.step_of_frame.to(dev)
    out = match.index[steps]
    ranked = None if match.ranked is None else match.ranked[steps]
    if ref is not None:
        ref_frames = ref.frames.to(dev)
        out = torch.where(out >= 0, ref_frames[out.clamp(min=0)], out)
        if ranked is not None:
            ranked = torch.where(ranked >= 0, ref_frames[ranked.clamp(min=0)], ranked)
    speed = None
    if match.speed is not None:
        # steps per frame on each side turn a speed in steps into one in frames
        speed = match.speed[steps] * _steps_per_frame(query).to(dev)
        if ref is not None:
            speed = speed / _steps_per_frame(ref).to(dev)[out.clamp(min=0)].clamp_min(1e-3)
        speed = torch.where(out >= 0, speed, torch.full_like(speed, float("nan")))
    return Match(out, match.cost[steps], ranked, speed)


def _steps_per_frame(traverse: ResampledTraverse, half_window: int = 5) -> torch.Tensor:
    """(N,) float64 local number of distance steps per original frame (centred difference).

    Smoothed over ``half_window`` frames on each side, since nearest-step indices move
    in whole steps.
    """
    steps = traverse.step_of_frame.double()
    n = steps.numel()
    if n < 2:
        return torch.ones(n, dtype=torch.float64)
    i = torch.arange(n)
    lo, hi = (i - half_window).clamp(min=0), (i + half_window).clamp(max=n - 1)
    return (steps[hi] - steps[lo]) / (hi - lo).double()
