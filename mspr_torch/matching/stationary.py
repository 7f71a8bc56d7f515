"""Standing still: query frames that repeat the previous one, held in place by speed search.

A vehicle that stops keeps recording nearly the same frame. Every speed hypothesis moves
on along the reference (at least ``min_speed`` frames per frame), so during a stop the
answers run on past the place where the vehicle stands, and every window spanning the
stop is bent for as long as the longest window, under every hypothesis.

Without odometry, the frames themselves say when the vehicle may stand still: a frame whose
feature distance to the previous frame is far below the usual one
(:func:`stationary_frames`). Looking still is not being still, though: a traverse recorded
at the same times as the reference (frame for frame) stands still where the reference
does, and a slow creep past a featureless place looks still too. A query stop (two or
more stationary frames in a row; one repeat is a slow frame) is therefore held (its frames
take the step of the frame before them, speed 0) only where the reference, at the place the
query had reached when it stopped, keeps moving (:func:`stops_to_hold`); where the
reference stands still there too, frame-by-frame matching already keeps both clocks in step.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import torch

#: Reference frames on each side of an answer checked for a reference stop (stops_to_hold).
HOLD_MARGIN = 10
#: Query frames before a stop whose answers place it (stops_to_hold).
HOLD_LOOKBACK = 10


def stationary_frames(features: torch.Tensor, ratio: float, window: int = 200) -> torch.Tensor:
    """Frames that repeat the previous one: where the vehicle stands still.

    Frame t is stationary when ``|x_t - x_{t-1}|^2`` is 0 or at most ``ratio`` times the
    median of the same distance over the last ``window`` moving (not stationary) frames
    before t. Causal: frame t's flag depends on frames 0 .. t only. The median comes from
    moving frames alone, so a long stop does not pull it down and end its own detection.

    Args:
        features: (N, D) features of one traverse (e.g. PCA), in driving order.
        ratio: threshold relative to the running median (>= 0; 0: exact repeats only).
        window: W >= 1 moving frames of the median.

    Returns:
        (N,) bool; frame 0 is never stationary.
    """
    if not (isinstance(features, torch.Tensor) and features.ndim == 2):
        raise ValueError(f"features must be an (N, D) tensor, got {getattr(features, 'shape', type(features))}")
    if not (ratio >= 0 and math.isfinite(ratio)):
        raise ValueError(f"ratio must be >= 0, got {ratio!r}")
    if not (isinstance(window, int) and window >= 1):
        raise ValueError(f"window must be an int >= 1, got {window!r}")
    x = features.detach().double().cpu()
    step = (x[1:] - x[:-1]).pow(2).sum(1).numpy()  # [N-1] distance of frame t+1 to frame t
    flags = np.zeros(x.shape[0], dtype=bool)
    rule = StillRule(ratio, window)
    for t, d in enumerate(step, start=1):
        flags[t] = rule.still(float(d))
    return torch.from_numpy(flags)


class StillRule:
    """The test of :func:`stationary_frames`, one frame at a time (a stream's frames as they come)."""

    def __init__(self, ratio: float, window: int) -> None:
        self.ratio = float(ratio)
        self.recent: deque[float] = deque(maxlen=window)  # the last W moving frames' distances

    def still(self, distance: float) -> bool:
        """Whether a frame at squared feature ``distance`` from the previous one stands still."""
        still = distance == 0.0 or (bool(self.recent) and distance <= self.ratio * float(np.median(self.recent)))
        if not still:
            self.recent.append(distance)
        return still


def stop_starts(stationary: torch.Tensor) -> list[tuple[int, int]]:
    """(N,) bool -> the stops as (first stationary frame, frames) pairs, in order."""
    values, counts = torch.unique_consecutive(stationary.cpu(), return_counts=True)
    starts = counts.cumsum(0) - counts
    return [(int(s), int(n)) for s, n in zip(starts[values], counts[values])]


def stops_to_hold(
    query_stationary: torch.Tensor,
    reference_stationary: torch.Tensor,
    answers: torch.Tensor,
    margin: int = HOLD_MARGIN,
    lookback: int = HOLD_LOOKBACK,
) -> torch.Tensor:
    """The query's stops where the reference keeps moving: the frames to hold still.

    A stop is two or more stationary frames in a row; one repeated frame is a slow frame
    (a query at 0.75x repeats every third frame), which the speed hypotheses cover. Each
    stop is held from its second stationary frame on (causal: a frame is held once it and
    the one before it stand still; the first moves on by one step, within a frame of the
    place). Where the query stopped is read from the answers of the ``lookback`` frames
    before the stop. Holding a stop the reference shares bends every window across it, so
    the test is cautious: the stop is not held when any of those answers lies within
    ``margin`` frames of a stationary reference frame (both may stand still there), nor
    when none of them is answered.

    Args:
        query_stationary: (Q,) bool. reference_stationary: (R,) bool.
        answers: (Q,) long reference frame answered at each query frame (-1: none),
            e.g. the answers of equal-speed or grid matching.
        margin: reference frames on each side of an answer checked for a stop (on
            nordland_dev the two seasons' detections of one standstill start up to 5
            frames apart; 10 leaves room for that).
        lookback: query frames before the stop whose answers place it (on nordland_dev
            the answer just before a station is often another station: one answer is
            not enough).

    Returns:
        (Q,) bool, the query frames to hold.
    """
    if query_stationary.shape != answers.shape:
        raise ValueError(f"answers {tuple(answers.shape)} must have the query's shape {tuple(query_stationary.shape)}")
    hold = torch.zeros_like(query_stationary)
    near = near_reference_stops(reference_stationary, margin)
    at = answers.cpu()
    for start, length in stop_starts(query_stationary):
        if length >= 2 and holds_stop(at[max(0, start - lookback) : start], near):
            hold[start + 1 : start + length] = True
    return hold


def near_reference_stops(reference_stationary: torch.Tensor, margin: int = HOLD_MARGIN) -> torch.Tensor:
    """(R,) bool: a stationary reference frame lies within ``margin`` frames."""
    ref = reference_stationary.cpu().float()
    return torch.nn.functional.max_pool1d(ref[None, None], 2 * margin + 1, 1, margin)[0, 0] > 0


def holds_stop(answers_before: torch.Tensor, near: torch.Tensor) -> bool:
    """Whether a query stop is held, given the answers of the frames before it (-1: none) and
    :func:`near_reference_stops`: some answered, none near a stationary reference frame."""
    places = answers_before[answers_before >= 0]
    return bool(places.numel()) and not bool(near[places].any())
