"""``load_synthetic``: the demo route pair, a day reference and a dusk query of one street.

The reference drives at a constant speed, one frame every ``frame_spacing_m`` metres, in
good daylight. The query drives the same street at dusk, at a smoothly varying speed
within ``query_speed_range`` times the reference's (so Q != R and frames are not
one-to-one), up to ``query_lateral_m`` metres further from the facades (a lane offset,
which changes the scale of every layer), with small pitch and roll jitter. Ground truth
comes from positions: query frame q matches reference frame r when they are within
``tolerance_m`` metres (default 3 m, i.e. +-3 reference frames at the default 1 m
spacing, about a fifth of the facade one frame sees).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mspr_torch.data.ground_truth import metre_tolerance_mask
from mspr_torch.data.route import Route, RoutePair
from mspr_torch.data.synthetic.camera import Camera
from mspr_torch.data.synthetic.conditions import day, dusk
from mspr_torch.data.synthetic.store import entry_path, load_pair, route_key, save_pair
from mspr_torch.data.synthetic.world import World, smooth_unit

log = logging.getLogger(__name__)

_FRAME_RATE_HZ = 10.0
_ODOMETRY_NOISE = 0.02  # relative per-step odometry error


def load_synthetic(
    *,
    n_frames: int = 600,
    seed: int = 0,
    image_size: Sequence[int] = (96, 128),
    frame_spacing_m: float = 1.0,
    query_speed_range: Sequence[float] = (0.7, 1.3),
    query_lateral_m: float = 1.0,
    aliasing: float = 0.5,
    appearance_change: float = 1.0,
    tolerance_m: float = 3.0,
    name: str = "synthetic",
    train_conditions: Sequence[float] = (),
    odometry_scale_error: float = 0.03,
    cache_dir: str | Path | None = None,
) -> RoutePair:
    """Generate the demo route pair: a procedural street, day reference and dusk query.

    Deterministic: the same arguments give identical arrays. With ``cache_dir`` the pair
    rendered once is kept there and read back by later calls with the same arguments
    (:mod:`mspr_torch.data.synthetic.store`: the key covers the renderer's source too).

    Args:
        n_frames: R, reference frames (one every ``frame_spacing_m``; the route is
            ``(n_frames - 1) * frame_spacing_m`` metres long).
        seed: seed of the numpy Generator that draws the world and both traverses.
        image_size: (H, W) of the rendered frames (at least 16 x 16).
        frame_spacing_m: distance between consecutive reference frames, metres.
        query_speed_range: (low, high) query speed relative to the reference; the speed
            varies smoothly within it, so the query has a different number of frames.
        query_lateral_m: largest lateral offset of the query camera, metres (0..3); it
            varies smoothly along the route between 0 and this value.
        aliasing: fraction (0..0.9) of the route made of repeated look-alike motifs.
        appearance_change: strength (0..1) of the day-to-dusk change of the query;
            0 leaves only sensor noise and the viewpoint/speed differences.
        tolerance_m: ground-truth radius, metres.
        name: dataset name.
        train_conditions: dusk strengths (0..1) of more traverses of the reference's path
            (same positions, own sensor noise), to train the heads under several conditions
            (``RoutePair.training``); drawn from generators of their own, so that they leave
            the reference and the query unchanged.
        odometry_scale_error: relative scale error of the query's odometer (0.03: it
            reads 3 % long), on top of the per-step noise of both traverses' odometry;
            distance resampling uses the odometry, the ground truth the positions.
        cache_dir: folder of rendered routes (e.g. the feature cache's), or None to render
            every time.

    Returns:
        RoutePair whose routes hold (N, H, W, 3) uint8 frames, positions_m (N, 2),
        timestamps_s (N,) and odometry_m (N,); ground truth (Q, R) from positions
        within ``tolerance_m``.
    """
    if not -0.5 < float(odometry_scale_error) < 0.5:
        raise ValueError(f"odometry_scale_error must be in (-0.5, 0.5), got {odometry_scale_error!r}")
    height, width = _check_args(
        n_frames, image_size, frame_spacing_m, query_speed_range, query_lateral_m,
        aliasing, appearance_change, tolerance_m,
    )
    arguments = {
        "n_frames": int(n_frames), "seed": int(seed), "image_size": [height, width],
        "frame_spacing_m": float(frame_spacing_m), "query_speed_range": [float(v) for v in query_speed_range],
        "query_lateral_m": float(query_lateral_m), "aliasing": float(aliasing),
        "appearance_change": float(appearance_change), "tolerance_m": float(tolerance_m), "name": str(name),
        "train_conditions": [float(v) for v in train_conditions],
        "odometry_scale_error": float(odometry_scale_error),
    }
    if cache_dir is None:
        return _render_pair(**arguments)
    key = route_key(arguments)
    path = entry_path(cache_dir, str(name), key)
    pair = load_pair(path, key)
    if pair is not None:
        log.info("synthetic route %r: %d reference, %d query frames, rendered earlier (%s)",
                 name, len(pair.reference), len(pair.query), path)
        return pair
    pair = _render_pair(**arguments)
    save_pair(path, pair, key)
    log.info("synthetic route %r kept in %s", name, path)
    return pair


def _render_pair(
    *, n_frames: int, seed: int, image_size: list[int], frame_spacing_m: float,
    query_speed_range: list[float], query_lateral_m: float, aliasing: float,
    appearance_change: float, tolerance_m: float, name: str, train_conditions: list[float],
    odometry_scale_error: float,
) -> RoutePair:
    """Render the pair of :func:`load_synthetic` (arguments checked there)."""
    height, width = image_size
    speed_lo, speed_hi = (float(v) for v in query_speed_range)
    rng = np.random.default_rng(seed)
    route_m = (n_frames - 1) * frame_spacing_m
    cam = Camera.make(height, width)
    world = World.generate(rng, route_m, cam, aliasing)

    ref_s = np.arange(n_frames) * frame_spacing_m
    ref_lat = np.zeros(n_frames)
    qry_s = _query_arc_lengths(rng, route_m, frame_spacing_m, speed_lo, speed_hi)
    qry_lat = -query_lateral_m * smooth_unit(rng, qry_s, periods_m=(80.0, 250.0), positive=True)
    n_q = len(qry_s)
    pitch_px = 0.02 * height * smooth_unit(rng, np.arange(n_q), periods_m=(30.0, 90.0))
    roll_deg = 1.0 * smooth_unit(rng, np.arange(n_q), periods_m=(40.0, 120.0))

    ref_frames = world.render(ref_s, ref_lat, day(), np.random.default_rng(rng.integers(2**63)))
    qry_frames = world.render(
        qry_s, qry_lat, dusk(appearance_change), np.random.default_rng(rng.integers(2**63)),
        pitch_px=pitch_px, roll_deg=roll_deg,
    )

    ref_pos = world.position(ref_s, ref_lat)
    qry_pos = world.position(qry_s, qry_lat)
    reference = _route(f"{name}_day", ref_frames, ref_pos, rng)
    # the query's odometer drifts (a scale error on top of per-step noise), as a real one does
    query = _route(f"{name}_dusk", qry_frames, qry_pos, rng, odometry_scale=1.0 + float(odometry_scale_error))
    gt = metre_tolerance_mask(qry_pos, ref_pos, tolerance_m)
    training = []
    for i, strength in enumerate(train_conditions):
        if not 0.0 <= float(strength) <= 1.0:
            raise ValueError(f"train_conditions[{i}] must be a dusk strength in [0, 1], got {strength}")
        # generators of their own, so that asking for them leaves both traverses as they are
        frames = world.render(ref_s, ref_lat, dusk(float(strength)), np.random.default_rng([seed, 1, i]))
        training.append(_route(f"{name}_dusk{float(strength):g}_train", frames, ref_pos,
                               np.random.default_rng([seed, 2, i])))
    log.info(
        "synthetic route %r: %d reference, %d query frames of %dx%d, %.0f m, aliasing %.2f",
        name, n_frames, n_q, height, width, route_m, aliasing,
    )
    return RoutePair(name, reference, query, gt, {"metres": float(tolerance_m)}, training=tuple(training))


def _check_args(
    n_frames, image_size, frame_spacing_m, query_speed_range, query_lateral_m,
    aliasing, appearance_change, tolerance_m,
) -> tuple[int, int]:
    """Raise a ValueError naming the first bad argument; return (H, W)."""
    if int(n_frames) != n_frames or n_frames < 2:
        raise ValueError(f"n_frames must be an integer >= 2, got {n_frames!r}")
    size = tuple(image_size)
    if len(size) != 2 or any(int(v) != v or v < 16 for v in size):
        raise ValueError(f"image_size must be (H, W) integers >= 16, got {image_size!r}")
    if not frame_spacing_m > 0:
        raise ValueError(f"frame_spacing_m must be > 0, got {frame_spacing_m!r}")
    speeds = tuple(query_speed_range)
    if len(speeds) != 2 or not 0 < speeds[0] <= speeds[1]:
        raise ValueError(
            f"query_speed_range must be (low, high) with 0 < low <= high, got {query_speed_range!r}"
        )
    if not 0 <= query_lateral_m <= 3:
        raise ValueError(f"query_lateral_m must be in [0, 3] metres, got {query_lateral_m!r}")
    if not 0 <= aliasing <= 0.9:
        raise ValueError(f"aliasing must be in [0, 0.9], got {aliasing!r}")
    if not 0 <= appearance_change <= 1:
        raise ValueError(f"appearance_change must be in [0, 1], got {appearance_change!r}")
    if not tolerance_m > 0:
        raise ValueError(f"tolerance_m must be > 0, got {tolerance_m!r}")
    return int(size[0]), int(size[1])


def _query_arc_lengths(
    rng: np.random.Generator, route_m: float, spacing_m: float, lo: float, hi: float
) -> np.ndarray:
    """(Q,) arc lengths of the query frames: one per frame period at a speed in [lo, hi]."""
    n_max = int(np.ceil(route_m / (lo * spacing_m))) + 2
    speed = lo + (hi - lo) * smooth_unit(rng, np.arange(n_max), periods_m=(150.0, 400.0), positive=True)
    s = np.concatenate([[0.0], np.cumsum(speed * spacing_m)])
    return s[s <= route_m + 1e-9]


def _route(
    name: str, frames: np.ndarray, positions_m: np.ndarray, rng: np.random.Generator, odometry_scale: float = 1.0
) -> Route:
    """A traverse as a Route: timestamps at the frame rate, odometry from the positions."""
    return Route(
        name=name,
        frames=frames,
        positions_m=positions_m,
        timestamps_s=np.arange(len(frames)) / _FRAME_RATE_HZ,
        odometry_m=_odometry(rng, positions_m) * odometry_scale,
    )


def _odometry(rng: np.random.Generator, pos: np.ndarray) -> np.ndarray:
    """(N,) distance travelled from the position steps, with a relative per-step error."""
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    steps = steps * (1.0 + _ODOMETRY_NOISE * rng.standard_normal(len(steps)))
    return np.concatenate([[0.0], np.cumsum(np.abs(steps))])
