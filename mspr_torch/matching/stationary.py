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
    recent: deque[float] = deque(maxlen=window)  # the last W moving frames' distances
    for t, d in enumerate(step, start=1):
        still = d == 0.0 or (bool(recent) and d <= ratio * float(np.median(recent)))
        flags[t] = still
        if not still:
            recent.append(float(d))
    return torch.from_numpy(flags)


def stop_starts(stationary: torch.Tensor) -> list[tuple[int, int]]:
    """(N,) bool -> the stops as (first stationary frame, frames) pairs, in order."""
    values, counts = torch.unique_consecutive(stationary.cpu(), return_counts=True)
    starts = counts.cumsum(0) - counts
    return [(int(s), int(n)) for s, n in zip(starts[values], counts[values])]


def stops_to_hold(
    query_stationary: torch.Tensor,
    reference_stationary: torch.Tensor,
    answers: torch.Tensor,
    margin: int = 10,
    lookback: int = 10,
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
    ref = reference_stationary.cpu()
    # near[r]: a stationary reference frame within margin of r
    near = torch.nn.functional.max_pool1d(ref.float()[None, None], 2 * margin + 1, 1, margin)[0, 0] > 0
    at = answers.cpu()
    for start, length in stop_starts(query_stationary):
        if length < 2:
            continue
        places = at[max(0, start - lookback) : start]
        places = places[places >= 0]
        if places.numel() == 0 or bool(near[places].any()):
            continue
        hold[start + 1 : start + length] = True
    return hold
