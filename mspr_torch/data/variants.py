"""Speed variants of a route pair: the query re-driven at another speed, without GPS.

Sequence matching (Milford & Wyeth 2012, SeqSLAM; Chen et al. 2016, multi-scale place
fields) assumes the query advances about one reference frame per frame. A *variant*
replays the query traverse at another speed by dropping frames (faster) or repeating
them (slower, or a stop), keeping the ground truth: each frame of the variant is an
original query frame, so its ground-truth row is that frame's row.

Vocabulary. *Original frames* are the query frames of the input pair, indices
``0..Q-1``. *Output frames* are the frames of the variant, ``k = 0..K-1``; output frame
k shows original frame ``frames[k]``. A *speed profile* gives the speed of every step
``k -> k+1`` in original frames per output frame (1 = as recorded, 2 = twice as fast,
0 = standing still). :func:`speed_profile_frames` turns a profile into frame indices;
:data:`SPEED_PROFILES` holds the profiles by kind (``constant``, ``smooth``, ``stop``,
``burst``); :func:`with_query_frames` applies any selection and :func:`speed_variant`
a named profile. :func:`load_speed_variant` is the same as a dataset loader, so a
``dataset`` config node can wrap another one (``base``) in a variant.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch

from mspr_torch.data.route import Route, RoutePair

#: Added before flooring positions, so that e.g. 3 * (4/3) summed in floating point
#: (3.9999999999999996) still lands on frame 4.
_FLOOR_EPS = 1e-9


def speed_profile_frames(n_frames: int, speeds: Sequence[float] | np.ndarray) -> np.ndarray:
    """Original frame indices of a variant driven with per-step speeds.

    Output frame 0 shows original frame 0. The position of output frame k is
    ``t_k = speeds[0] + ... + speeds[k-1]`` original frames (``t_0 = 0``), and it shows
    frame ``floor(t_k + 1e-9)``. The variant stops before the first position past the
    last original frame, so it holds at most ``len(speeds) + 1`` frames and ends early
    when the speeds do not reach the end of the route.

    Examples: speed 4/3 gives 0, 1, 2, 4, 5, 6, 8, ... (every 4th frame dropped);
    speed 3/4 gives 0, 0, 1, 2, 3, 3, 4, 5, 6, ... (every 3rd frame repeated); speed 0
    repeats the current frame (a stop).

    Args:
        n_frames: Q, original query frames (>= 1).
        speeds: (K,) non-negative finite speeds, original frames per output frame.

    Returns:
        (K',) int64 non-decreasing indices into the original frames, K' <= K + 1.
    """
    _check_frame_count(n_frames)
    speeds = np.asarray(speeds, dtype=np.float64)
    if speeds.ndim != 1:
        raise ValueError(f"speeds must be a 1-D sequence, got shape {speeds.shape}")
    bad = np.flatnonzero(~np.isfinite(speeds) | (speeds < 0))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"speeds must be finite and >= 0, got speeds[{i}] = {speeds[i].item()!r}")
    positions = np.concatenate([[0.0], np.cumsum(speeds)])  # (K+1,) original frames
    frames = np.floor(positions + _FLOOR_EPS).astype(np.int64)
    return frames[frames < n_frames]  # non-decreasing, so this keeps a prefix


def constant_speeds(n_frames: int, *, speed: float) -> np.ndarray:
    """A constant speed: 4/3 drops every 4th frame, 1.5 every 3rd, 3/4 repeats every 3rd.

    Args:
        n_frames: Q, original query frames. speed: original frames per output frame (> 0).

    Returns:
        (K,) speeds, enough steps to reach the last original frame.
    """
    _check_positive("speed", speed)
    return np.full(_steps_to_end(n_frames, speed), float(speed))


def smooth_speeds(
    n_frames: int,
    *,
    speed_lo: float = 0.7,
    speed_hi: float = 1.4,
    period_frames: float = 300.0,
    phase_rad: float = 0.0,
) -> np.ndarray:
    """A sinusoid between two speeds: ``mid + amp * sin(2 pi k / period_frames + phase_rad)``.

    ``mid = (speed_lo + speed_hi) / 2`` and ``amp = (speed_hi - speed_lo) / 2``; k counts
    output frames, so the period is in output frames (time at a fixed frame rate).

    Args:
        n_frames: Q, original query frames.
        speed_lo: lowest speed (> 0). speed_hi: highest speed (>= speed_lo).
        period_frames: period of the oscillation, output frames (> 0).
        phase_rad: phase at output frame 0; 0 starts at ``mid``, speeding up.

    Returns:
        (K,) speeds, enough steps to reach the last original frame.
    """
    _check_positive("speed_lo", speed_lo)
    if not speed_hi >= speed_lo:
        raise ValueError(f"speed_hi must be >= speed_lo = {speed_lo!r}, got {speed_hi!r}")
    _check_positive("period_frames", period_frames)
    k = np.arange(_steps_to_end(n_frames, speed_lo), dtype=np.float64)
    mid, amp = (speed_lo + speed_hi) / 2.0, (speed_hi - speed_lo) / 2.0
    return mid + amp * np.sin(2.0 * math.pi * k / float(period_frames) + float(phase_rad))


def stop_speeds(n_frames: int, *, stop_frames: int, at_frame: int | None = None) -> np.ndarray:
    """Speed 1 with one stop: original frame ``at_frame`` is shown ``stop_frames`` extra times.

    The variant has ``n_frames + stop_frames`` frames; ``at_frame`` appears
    ``stop_frames + 1`` times in a row.

    Args:
        n_frames: Q, original query frames.
        stop_frames: output frames added by the stop (>= 0).
        at_frame: original frame where the vehicle stands still; None: ``n_frames // 2``.

    Returns:
        (n_frames - 1 + stop_frames,) speeds: 1, and 0 at steps ``at_frame`` to
        ``at_frame + stop_frames - 1``.
    """
    _check_frame_count(n_frames)
    if int(stop_frames) != stop_frames or stop_frames < 0:
        raise ValueError(f"stop_frames must be an integer >= 0, got {stop_frames!r}")
    at = n_frames // 2 if at_frame is None else at_frame
    if int(at) != at or not 0 <= at < n_frames:
        raise ValueError(f"at_frame must be an integer in [0, {n_frames - 1}], got {at_frame!r}")
    at, stop = int(at), int(stop_frames)
    speeds = np.ones(n_frames - 1 + stop)
    speeds[at : at + stop] = 0.0
    return speeds


def burst_speeds(
    n_frames: int,
    *,
    speed: float = 2.5,
    burst_frames: int = 5,
    every_frames: int = 200,
    first_frame: int = 100,
) -> np.ndarray:
    """Speed 1 with short bursts: ``burst_frames`` steps at ``speed``, every ``every_frames``.

    Bursts start at output frames ``first_frame, first_frame + every_frames, ...`` (time,
    not place); a burst of b steps at speed v skips about ``b * (v - 1)`` original frames.

    Args:
        n_frames: Q, original query frames.
        speed: speed during a burst (> 0; 2-3 for a sudden acceleration).
        burst_frames: steps per burst (>= 1).
        every_frames: output frames from one burst start to the next (>= burst_frames).
        first_frame: output frame of the first burst (>= 0).

    Returns:
        (K,) speeds, enough steps to reach the last original frame.
    """
    _check_positive("speed", speed)
    for arg, value, low in (("burst_frames", burst_frames, 1), ("every_frames", every_frames, 1),
                            ("first_frame", first_frame, 0)):
        if int(value) != value or value < low:
            raise ValueError(f"{arg} must be an integer >= {low}, got {value!r}")
    if every_frames < burst_frames:
        raise ValueError(
            f"every_frames must be >= burst_frames = {burst_frames}, got {every_frames!r}"
        )
    speeds = np.ones(_steps_to_end(n_frames, min(1.0, float(speed))))
    for start in range(int(first_frame), len(speeds), int(every_frames)):
        speeds[start : start + int(burst_frames)] = float(speed)
    return speeds


#: The speed profiles by kind: ``profile(n_frames, **params) -> (K,) speeds``.
SPEED_PROFILES: dict[str, Callable[..., np.ndarray]] = {
    "constant": constant_speeds,
    "smooth": smooth_speeds,
    "stop": stop_speeds,
    "burst": burst_speeds,
}


def variant_frames(n_frames: int, kind: str, **params) -> np.ndarray:
    """Original frame indices of the profile ``kind`` with ``params``.

    Args:
        n_frames: Q, original query frames.
        kind: a key of :data:`SPEED_PROFILES`. params: that profile's keyword arguments.

    Returns:
        (K,) int64 indices into the original frames (see :func:`speed_profile_frames`).
    """
    return speed_profile_frames(n_frames, _profile(kind)(n_frames, **params))


def variant_label(kind: str, **params) -> str:
    """Short name of a variant, e.g. ``1.33x``, ``0.70-1.40x``, ``stop20@850``, ``burst2.5x``.

    Args:
        kind: a key of :data:`SPEED_PROFILES`. params: its keyword arguments (defaults filled in
            by the profile's signature are not known here, so they are left out of the label).
    """
    _profile(kind)
    if kind == "constant":
        return f"{params['speed']:.2f}x"
    if kind == "smooth":
        return f"{params.get('speed_lo', 0.7):.2f}-{params.get('speed_hi', 1.4):.2f}x"
    if kind == "stop":
        at = params.get("at_frame")
        return f"stop{params['stop_frames']}" + ("" if at is None else f"@{at}")
    return f"burst{params.get('speed', 2.5):g}x"


def true_speed(frames: Sequence[int] | np.ndarray) -> np.ndarray:
    """Speed of each frame of a variant, original frames per output frame.

    Centred finite differences of the original indices (``np.gradient``: one-sided at
    both ends), e.g. 0.75 on average for a 3/4 variant and 0 inside a stop.

    Args:
        frames: (K,) original frame indices, K >= 2.

    Returns:
        (K,) float64 speeds.
    """
    idx = np.asarray(frames)
    if idx.ndim != 1 or len(idx) < 2:
        raise ValueError(
            f"frames must be a 1-D sequence of at least 2 indices, got shape {idx.shape}"
        )
    return np.gradient(idx.astype(np.float64))


def with_query_frames(
    pair: RoutePair,
    frames: Sequence[int] | np.ndarray,
    *,
    name: str | None = None,
    drop_distance: bool = False,
) -> RoutePair:
    """The pair with its query replaced by the selected (possibly repeated) query frames.

    Frames, ``positions_m``, ``timestamps_s`` and ``odometry_m`` of the query are taken at
    ``frames`` (those present); the ground truth's rows are the selected rows; the
    reference, the pair's name and its tolerance are unchanged.

    Args:
        pair: the route pair (Q query frames).
        frames: (K,) integer indices into the query, each in ``[0, Q)``; repeats allowed.
        name: name of the new query traverse; None keeps the original's.
        drop_distance: drop the query's ``positions_m`` and ``odometry_m`` so it has no
            distance, like a traverse recorded without GPS: the pipeline then matches
            frames as they are instead of resampling both traverses by distance (which
            would undo the speed change).

    Returns:
        RoutePair with K query frames and a (K, R) ground truth.
    """
    n = len(pair.query)
    idx = _check_frames(frames, n, pair.query.name)
    query = _take(pair.query, idx, name=pair.query.name if name is None else name,
                  drop_distance=drop_distance)
    gt = pair.ground_truth[torch.from_numpy(idx)].clone()  # (K, R)
    return RoutePair(pair.name, pair.reference, query, gt, dict(pair.tolerance), training=pair.training)


def speed_variant(
    pair: RoutePair, kind: str, *, drop_distance: bool = False, **params
) -> RoutePair:
    """The pair with its query driven at the speed profile ``kind``.

    The query is named ``<query>@<label>`` (:func:`variant_label`, e.g. ``winter@1.33x``).
    Its timestamps, when present, restart at the original first timestamp and advance by
    the original median frame period: the camera keeps its frame rate while the vehicle
    changes speed (taking the original timestamps would repeat them during a stop).

    Args:
        pair: the route pair (Q query frames).
        kind: a key of :data:`SPEED_PROFILES`: ``constant`` (speed), ``smooth`` (speed_lo,
            speed_hi, period_frames, phase_rad), ``stop`` (stop_frames, at_frame),
            ``burst`` (speed, burst_frames, every_frames, first_frame).
        drop_distance: see :func:`with_query_frames`.
        params: the profile's keyword arguments.

    Returns:
        RoutePair with the variant query and its (K, R) ground truth.
    """
    frames = variant_frames(len(pair.query), kind, **params)
    name = f"{pair.query.name}@{variant_label(kind, **params)}"
    variant = with_query_frames(pair, frames, name=name, drop_distance=drop_distance)
    stamps = pair.query.timestamps_s
    if stamps is None:
        return variant
    period_s = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.0
    query = Route(
        name=variant.query.name,
        frames=variant.query.frames,
        positions_m=variant.query.positions_m,
        timestamps_s=stamps[0] + period_s * np.arange(len(frames)),
        odometry_m=variant.query.odometry_m,
    )
    return RoutePair(
        variant.name, variant.reference, query, variant.ground_truth, variant.tolerance,
        training=variant.training,
    )


def truncate_pair(pair: RoutePair, max_frames: int) -> RoutePair:
    """The first ``max_frames`` frames of both traverses (fewer where a traverse is shorter).

    Traverses that are cut are named ``<name>[:<max_frames>]``; the ground truth is the
    top-left block of the original.

    Args:
        pair: the route pair. max_frames: frames to keep per traverse (>= 1).

    Returns:
        RoutePair with ``min(R, max_frames)`` reference and ``min(Q, max_frames)`` query frames.
    """
    if int(max_frames) != max_frames or max_frames < 1:
        raise ValueError(f"max_frames must be an integer >= 1, got {max_frames!r}")
    routes = []
    for route in (pair.reference, pair.query):
        if len(route) <= max_frames:
            routes.append(route)
        else:
            idx = np.arange(int(max_frames))
            name = f"{route.name}[:{int(max_frames)}]"
            routes.append(_take(route, idx, name=name, drop_distance=False))
    ref, qry = routes
    training = tuple(
        r if len(r) <= max_frames
        else _take(r, np.arange(int(max_frames)), name=f"{r.name}[:{int(max_frames)}]", drop_distance=False)
        for r in pair.training
    )
    gt = pair.ground_truth[: len(qry), : len(ref)].clone()  # (Q', R')
    return RoutePair(pair.name, ref, qry, gt, dict(pair.tolerance), training=training)


def load_speed_variant(
    *,
    base: RoutePair,
    kind: str,
    max_frames: int | None = None,
    drop_distance: bool = False,
    **params,
) -> RoutePair:
    """Dataset loader of a speed variant: ``base`` cut to ``max_frames``, then varied.

    For ``conf`` and Hydra: ``base`` is another dataset node, which Hydra instantiates
    first, e.g. ``{_target_: mspr_torch.data.variants.load_speed_variant, kind: constant,
    speed: 1.5, base: {_target_: mspr_torch.data.loaders.load_corridor, ...}}``.
    ``kind=constant, speed=1`` keeps the query as it is (only ``max_frames`` and
    ``drop_distance`` act).

    Args:
        base: the route pair to vary. kind: a key of :data:`SPEED_PROFILES`.
        max_frames: keep only the first frames of both traverses (:func:`truncate_pair`); None: all.
        drop_distance: see :func:`with_query_frames`.
        params: the profile's keyword arguments.

    Returns:
        RoutePair with the variant query.
    """
    if not isinstance(base, RoutePair):
        raise ValueError(
            f"base must be a RoutePair (a dataset node with a _target_), got {type(base).__name__}"
        )
    if max_frames is not None:
        base = truncate_pair(base, max_frames)
    return speed_variant(base, kind, drop_distance=drop_distance, **params)


def _profile(kind: str) -> Callable[..., np.ndarray]:
    if kind not in SPEED_PROFILES:
        raise ValueError(f"unknown speed profile kind {kind!r}; valid: {', '.join(SPEED_PROFILES)}")
    return SPEED_PROFILES[kind]


def _take(route: Route, idx: np.ndarray, *, name: str, drop_distance: bool) -> Route:
    """The route's frames and per-frame fields at ``idx`` ((K,) int64)."""
    if route.is_files:
        frames = [route.frames[i] for i in idx.tolist()]
    else:
        frames = route.frames[idx]  # (K, H, W, 3)

    def at(values: np.ndarray | None) -> np.ndarray | None:
        return None if values is None else values[idx]

    return Route(
        name=name,
        frames=frames,
        positions_m=None if drop_distance else at(route.positions_m),
        timestamps_s=at(route.timestamps_s),
        odometry_m=None if drop_distance else at(route.odometry_m),
    )


def _check_frames(frames: Sequence[int] | np.ndarray, n: int, route_name: str) -> np.ndarray:
    """(K,) int64 indices, or a ValueError naming the first bad entry."""
    arr = np.asarray(frames)
    if arr.ndim != 1 or len(arr) == 0:
        raise ValueError(
            f"frames must be a non-empty 1-D sequence of indices, got shape {arr.shape}"
        )
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"frames must be integer indices, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        bad = np.flatnonzero(~np.isfinite(arr) | (arr != np.round(arr)))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"frames must be integer indices, got frames[{i}] = {arr[i].item()!r}")
    bad = np.flatnonzero((arr < 0) | (arr >= n))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"frames[{i}] = {arr[i].item()!r} is out of range for query {route_name!r} "
            f"with {n} frames (valid: 0..{n - 1})"
        )
    return arr.astype(np.int64)


def _check_positive(arg: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{arg} must be a finite number > 0, got {value!r}")


def _check_frame_count(n_frames: int) -> None:
    if int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames must be an integer >= 1, got {n_frames!r}")


def _steps_to_end(n_frames: int, min_speed: float) -> int:
    """Steps at ``min_speed`` or faster that reach the last of ``n_frames`` frames."""
    _check_frame_count(n_frames)
    return int(math.ceil((n_frames - 1) / min_speed + _FLOOR_EPS)) + 1
