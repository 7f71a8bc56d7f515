"""The built-in demo route: a procedural street traversed twice (``dataset=synthetic``).

A stand-in, generated from a seed with no download, for the driving datasets of Chen,
Jacobson, Milford et al. (QUT 2014-2016), with the two properties their method is built
around: consecutive frames overlap smoothly (appearance is a continuous function of
position, so sequences of frames are meaningful) and the route is perceptually aliased
(look-alike stretches recur, so a single frame is ambiguous while a long enough window
is not).

World. A 1-D street along a smooth planar path (heading within +-60 degrees, so the path
never comes back near itself): building blocks side by side (wall colour and texture,
window grid, doors, shop fronts with signs, alleys), street furniture at the kerb (lamp
posts, trees, signs), a ground plane (asphalt with a dashed edge line, kerb, paving),
a hazy skyline far behind and a sky with clouds. A fraction ``aliasing`` of the route
is made of a few multi-block motifs, each repeated about four times with small
differences (colour jitter, lit windows, door colours).

Camera. A pinhole camera looking sideways at the facades (60 degree horizontal field of
view, 1.6 m high, facades 12 m away, so one frame sees about 14 m of facade): every layer
is rendered in perspective from its depth, so nearer layers move faster across the
image (parallax) and the ground is a true plane. The reference drives at a constant
speed, one frame every ``frame_spacing_m`` metres, in good daylight.

Query. The same street at dusk: darker, warmer, lower contrast, a gamma change, a
different sky, some windows lit, more sensor noise and slight blur; driven at a
smoothly varying speed within ``query_speed_range`` times the reference's (so Q != R
and frames are not one-to-one), up to ``query_lateral_m`` metres further from the
facades (a lane offset, which changes the scale of every layer) with small pitch and
roll jitter. Ground truth comes from positions: query frame q matches reference frame r
when they are within ``tolerance_m`` metres (default 3 m, i.e. +-3 reference frames at
the default 1 m spacing, about a fifth of the facade one frame sees).

Measured with 24x32 grayscale thumbnails on the default pair: single-frame nearest
neighbour finds a correct reference frame for 75% of the queries, a 48-frame sequence
for 95% (see ``tests/data/test_synthetic.py``). Generating the default pair (600
reference frames of 96x128) takes about 1.3 s of CPU time.
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from mspr_torch.data.ground_truth import metre_tolerance_mask
from mspr_torch.data.route import Route, RoutePair

log = logging.getLogger(__name__)

# Street cross-section (metres, lateral coordinate measured from the reference camera
# track towards the facades).
_CAMERA_HEIGHT_M = 1.6
_FACADE_DEPTH_M = 12.0
_FURNITURE_DEPTH_M = 6.8
_SKYLINE_DEPTH_M = 60.0
_KERB_M = 6.3
_EDGE_LINE_M = 5.9
_GROUND_NEAR_M = 2.0  # nearest lateral coordinate the ground texture covers
_FACADE_TOP_M = 14.0
_FURNITURE_TOP_M = 7.5
_HORIZON_FRAC = 0.66  # horizon row as a fraction of the image height
_FOV_DEG = 60.0  # horizontal field of view
_MARGIN_PX = 4  # extra border rendered for the query's roll/pitch warp
_MAX_HEADING_DEG = 60.0
_FRAME_RATE_HZ = 10.0
_ODOMETRY_NOISE = 0.02  # relative per-step odometry error
_MOTIF_BLOCKS = 2
_MOTIF_COPIES = 4

# Wall palette (RGB): brick, sandstone, render, concrete, painted.
_WALL_PALETTE = np.array(
    [
        [150, 72, 58], [176, 96, 70], [196, 170, 128], [214, 196, 160], [226, 222, 210],
        [150, 150, 146], [110, 112, 118], [120, 140, 160], [170, 190, 170], [200, 160, 150],
        [90, 70, 60], [236, 210, 150],
    ],
    dtype=np.float64,
)
_SIGN_PALETTE = np.array(
    [[200, 30, 40], [30, 80, 170], [30, 140, 70], [230, 180, 20], [120, 40, 140], [230, 110, 20]],
    dtype=np.float64,
)


@dataclass(frozen=True)
class FolderExport:
    """Where :func:`save_as_folders` wrote a pair.

    Attributes:
        reference_dir: folder of reference images ``000000.png``, ...
        query_dir: folder of query images.
        reference_positions: CSV with header ``x,y`` (metres), one row per reference image.
        query_positions: CSV with header ``x,y`` (metres), one row per query image.
    """

    reference_dir: Path
    query_dir: Path
    reference_positions: Path
    query_positions: Path


@dataclass(frozen=True)
class _Block:
    """One building block of the street; lengths in metres, colours RGB 0..255."""

    start_m: float
    length_m: float
    height_m: float
    wall_rgb: tuple[float, float, float]
    wall_kind: int  # 0 plain render, 1 brick courses, 2 horizontal siding
    floor_m: float
    window_w_m: float
    window_h_m: float
    window_pitch_m: float
    glass_rgb: tuple[float, float, float]
    frame_rgb: tuple[float, float, float]
    shop: bool
    sign_rgb: tuple[float, float, float]
    door_frac: float
    door_rgb: tuple[float, float, float]
    gap_m: float
    gap_height_m: float
    furniture: tuple[tuple[int, float], ...]  # (kind, offset from block start in m)
    texture_seed: int  # shared by the copies of a motif
    instance_seed: int  # differs between copies (lit windows, blinds)


@dataclass(frozen=True)
class _Condition:
    """Appearance of one traverse."""

    gain: float
    gamma: float
    contrast: float
    cast: tuple[float, float, float]
    noise_std: float  # 0..255 units
    blur_sigma: float
    lit_fraction: float
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    cloud_rgb: tuple[float, float, float]
    gain_drift: float  # relative amplitude of slow gain changes along the route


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
) -> RoutePair:
    """Generate the demo route pair: a procedural street, day reference and dusk query.

    Deterministic: the same arguments give identical arrays.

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

    Returns:
        RoutePair whose routes hold (N, H, W, 3) uint8 frames, positions_m (N, 2),
        timestamps_s (N,) and odometry_m (N,); ground truth (Q, R) from positions
        within ``tolerance_m``.
    """
    height, width = _check_args(
        n_frames, image_size, frame_spacing_m, query_speed_range, query_lateral_m,
        aliasing, appearance_change, tolerance_m,
    )
    speed_lo, speed_hi = (float(v) for v in query_speed_range)
    rng = np.random.default_rng(seed)
    route_m = (n_frames - 1) * frame_spacing_m
    cam = _Camera.make(height, width)
    world = _World.generate(rng, route_m, cam, aliasing)

    ref_s = np.arange(n_frames) * frame_spacing_m
    ref_lat = np.zeros(n_frames)
    ref_cond = _day()
    qry_s = _query_arc_lengths(rng, route_m, frame_spacing_m, speed_lo, speed_hi)
    qry_lat = -query_lateral_m * _smooth_unit(rng, qry_s, periods_m=(80.0, 250.0), positive=True)
    qry_cond = _dusk(appearance_change)
    n_q = len(qry_s)
    pitch_px = 0.02 * height * _smooth_unit(rng, np.arange(n_q), periods_m=(30.0, 90.0))
    roll_deg = 1.0 * _smooth_unit(rng, np.arange(n_q), periods_m=(40.0, 120.0))

    ref_frames = world.render(ref_s, ref_lat, ref_cond, np.random.default_rng(rng.integers(2**63)))
    qry_frames = world.render(
        qry_s, qry_lat, qry_cond, np.random.default_rng(rng.integers(2**63)),
        pitch_px=pitch_px, roll_deg=roll_deg,
    )

    ref_pos = world.position(ref_s, ref_lat)
    qry_pos = world.position(qry_s, qry_lat)
    reference = Route(
        name=f"{name}_day",
        frames=ref_frames,
        positions_m=ref_pos,
        timestamps_s=np.arange(n_frames) / _FRAME_RATE_HZ,
        odometry_m=_odometry(rng, ref_pos),
    )
    query = Route(
        name=f"{name}_dusk",
        frames=qry_frames,
        positions_m=qry_pos,
        timestamps_s=np.arange(n_q) / _FRAME_RATE_HZ,
        odometry_m=_odometry(rng, qry_pos),
    )
    gt = metre_tolerance_mask(qry_pos, ref_pos, tolerance_m)
    log.info(
        "synthetic route %r: %d reference, %d query frames of %dx%d, %.0f m, aliasing %.2f",
        name, n_frames, n_q, height, width, route_m, aliasing,
    )
    return RoutePair(name, reference, query, gt, {"metres": float(tolerance_m)})


def save_as_folders(pair: RoutePair, out_dir: str | Path) -> FolderExport:
    """Write a pair as two image folders and two positions CSVs (the ``dataset=folders`` layout).

    ``out_dir/reference/000000.png ...``, ``out_dir/query/...``, and
    ``out_dir/reference.csv``, ``out_dir/query.csv`` with header ``x,y`` (metres), one row
    per image in sorted order. Each file is written atomically.

    Args:
        pair: a pair whose routes have positions (frames may be arrays or files).
        out_dir: destination folder (created).

    Returns:
        The paths written.
    """
    out_dir = Path(out_dir)
    paths = FolderExport(
        reference_dir=out_dir / "reference",
        query_dir=out_dir / "query",
        reference_positions=out_dir / "reference.csv",
        query_positions=out_dir / "query.csv",
    )
    for route, folder, csv_path in (
        (pair.reference, paths.reference_dir, paths.reference_positions),
        (pair.query, paths.query_dir, paths.query_positions),
    ):
        if route.positions_m is None:
            raise ValueError(f"route {route.name!r} has no positions_m; save_as_folders needs them")
        folder.mkdir(parents=True, exist_ok=True)
        digits = max(6, len(str(len(route) - 1)))
        for i, img in enumerate(route.iter_images()):
            ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            if not ok:
                raise ValueError(f"could not encode frame {i} of route {route.name!r} as PNG")
            _write_atomic(folder / f"{i:0{digits}d}.png", buf.tobytes())
        lines = ["x,y"] + [f"{x:.4f},{y:.4f}" for x, y in route.positions_m]
        _write_atomic(csv_path, ("\n".join(lines) + "\n").encode())
    log.info("wrote %s (%d + %d frames)", out_dir, len(pair.reference), len(pair.query))
    return paths


# --------------------------------------------------------------------------- checks


def _check_args(
    n_frames, image_size, frame_spacing_m, query_speed_range, query_lateral_m,
    aliasing, appearance_change, tolerance_m,
) -> tuple[int, int]:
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


# --------------------------------------------------------------------------- traverses


def _smooth_unit(
    rng: np.random.Generator, t: np.ndarray, periods_m: tuple[float, float], positive: bool = False
) -> np.ndarray:
    """A smooth random signal of t in [-1, 1] (or [0, 1] with ``positive``): three sinusoids."""
    periods = rng.uniform(*periods_m, size=3)
    phases = rng.uniform(0, 2 * np.pi, size=3)
    amps = rng.uniform(0.5, 1.0, size=3)
    x = (amps[:, None] * np.sin(2 * np.pi * t[None, :] / periods[:, None] + phases[:, None])).sum(0)
    x = x / amps.sum()  # in [-1, 1]
    x = np.clip(1.6 * x, -1.0, 1.0)  # use the whole range
    return 0.5 * (x + 1.0) if positive else x


def _query_arc_lengths(
    rng: np.random.Generator, route_m: float, spacing_m: float, lo: float, hi: float
) -> np.ndarray:
    """(Q,) arc lengths of the query frames: one per frame period at a speed in [lo, hi]."""
    n_max = int(np.ceil(route_m / (lo * spacing_m))) + 2
    speed = lo + (hi - lo) * _smooth_unit(rng, np.arange(n_max), periods_m=(150.0, 400.0), positive=True)
    s = np.concatenate([[0.0], np.cumsum(speed * spacing_m)])
    return s[s <= route_m + 1e-9]


def _odometry(rng: np.random.Generator, pos: np.ndarray) -> np.ndarray:
    """(N,) distance travelled from the position steps, with a relative per-step error."""
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    steps = steps * (1.0 + _ODOMETRY_NOISE * rng.standard_normal(len(steps)))
    return np.concatenate([[0.0], np.cumsum(np.abs(steps))])


def _day() -> _Condition:
    return _Condition(
        gain=1.0, gamma=1.0, contrast=1.0, cast=(1.0, 1.0, 1.0), noise_std=2.0,
        blur_sigma=0.0, lit_fraction=0.0, sky_top=(70, 130, 215), sky_horizon=(190, 215, 240),
        cloud_rgb=(245, 245, 250), gain_drift=0.03,
    )


def _dusk(a: float) -> _Condition:
    """Dusk with strength a in [0, 1] (0 = the day condition with noisier sensor)."""

    def mix(day, dusk):
        return tuple(float(d + a * (k - d)) for d, k in zip(day, dusk))

    day = _day()
    return _Condition(
        gain=1.0 - 0.42 * a,
        gamma=1.0 + 0.35 * a,
        contrast=1.0 - 0.25 * a,
        cast=mix((1, 1, 1), (1.12, 0.98, 0.8)),
        noise_std=2.0 + 5.0 * a,
        blur_sigma=0.7 * a,
        lit_fraction=0.35 * a,
        sky_top=mix(day.sky_top, (150, 135, 175)),
        sky_horizon=mix(day.sky_horizon, (250, 175, 125)),
        cloud_rgb=mix(day.cloud_rgb, (205, 160, 165)),
        gain_drift=0.03 + 0.07 * a,
    )


# --------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class _Camera:
    """Pinhole camera looking sideways at the facades; render size includes a margin."""

    height: int
    width: int
    f: float  # focal length, pixels
    cx: float
    hy: float  # horizon row in the render
    cols: np.ndarray  # (Wr,) column offsets from cx
    rows: np.ndarray  # (Hr,) row offsets from the horizon (down positive)

    @staticmethod
    def make(height: int, width: int) -> "_Camera":
        m = _MARGIN_PX
        f = width / 2.0 / np.tan(np.deg2rad(_FOV_DEG / 2))
        cx = m + (width - 1) / 2.0
        hy = m + _HORIZON_FRAC * height
        cols = (np.arange(width + 2 * m) - cx).astype(np.float64)
        rows = (np.arange(height + 2 * m) - hy).astype(np.float64)
        return _Camera(height, width, f, cx, hy, cols, rows)

    @property
    def render_shape(self) -> tuple[int, int]:
        return len(self.rows), len(self.cols)


# --------------------------------------------------------------------------- world


@dataclass
class _Texture:
    """A texture in metres: column = (s - s0) * ppm, row = (top_m - height_m) * ppm."""

    image: np.ndarray  # (Ht, Wt, C) uint8
    ppm: float
    s0: float
    top_m: float

    def __post_init__(self) -> None:
        # Per texture column: does anything opaque lie there (lets empty views be skipped).
        if self.image.shape[2] == 4:
            self.any_alpha = np.concatenate([[0], np.cumsum(self.image[..., 3].max(axis=0) > 0)])


class _World:
    """Geometry (path) and scene content of the street, rendered by :meth:`render`."""

    def __init__(self, rng, route_m, cam, blocks, ground, furniture, heading_fn, path_s, path_xy, s_lo, s_hi):
        self.route_m = route_m
        self.cam = cam
        self.blocks = blocks
        self.ground = ground
        self.furniture = furniture
        self._skyline = _skyline_boxes(rng, s_lo - 80.0, s_hi + 80.0)
        self._heading_fn = heading_fn
        self._path_s = path_s
        self._path_xy = path_xy
        self._facades: dict[float, _Texture] = {}

    @staticmethod
    def generate(rng: np.random.Generator, route_m: float, cam: _Camera, aliasing: float) -> "_World":
        view_m = cam.cols.max() * (_FACADE_DEPTH_M + 3.0) / cam.f + 2.0
        s_lo, s_hi = -view_m - 5.0, route_m + view_m + 5.0
        blocks = _layout(rng, s_lo, s_hi, aliasing)

        # Path: heading a smooth function of arc length within +-60 degrees of h0.
        periods = rng.uniform(120.0, 500.0, size=3)
        phases = rng.uniform(0, 2 * np.pi, size=3)
        amps = rng.uniform(0.4, 1.0, size=3)
        h0 = rng.uniform(-np.pi, np.pi)

        def heading(s: np.ndarray) -> np.ndarray:
            s = np.asarray(s, dtype=np.float64)[None]  # (1, N)
            x = (amps[:, None] * np.sin(2 * np.pi * s / periods[:, None] + phases[:, None])).sum(0)
            return h0 + np.deg2rad(_MAX_HEADING_DEG) * np.tanh(x / amps.sum() * 1.5)

        path_s = np.arange(s_lo, s_hi + 0.1, 0.1)
        h = heading(path_s)
        steps = 0.1 * np.stack([np.cos(h), np.sin(h)], axis=1)  # (n, 2)
        xy = np.concatenate([[[0.0, 0.0]], np.cumsum(steps[:-1], axis=0)])
        xy -= xy[np.searchsorted(path_s, 0.0)]  # reference start at the origin

        ground = _ground_texture(rng, s_lo, s_hi, cam, blocks)
        furniture = _furniture_texture(s_lo, s_hi, cam, blocks)
        return _World(rng, route_m, cam, blocks, ground, furniture, heading, path_s, xy, s_lo, s_hi)

    def position(self, s: np.ndarray, lateral_m: np.ndarray) -> np.ndarray:
        """(N, 2) positions in metres of cameras at arc lengths s (N,) and lateral offsets (N,)."""
        x = np.interp(s, self._path_s, self._path_xy[:, 0])
        y = np.interp(s, self._path_s, self._path_xy[:, 1])
        h = self._heading_fn(s)
        normal = np.stack([-np.sin(h), np.cos(h)], axis=1)  # towards the facades
        return np.stack([x, y], axis=1) + lateral_m[:, None] * normal

    def facade(self, lit_fraction: float) -> _Texture:
        if lit_fraction not in self._facades:
            self._facades[lit_fraction] = _facade_texture(self.blocks, self.cam, lit_fraction)
        return self._facades[lit_fraction]

    def render(
        self,
        s: np.ndarray,
        lateral_m: np.ndarray,
        cond: _Condition,
        rng: np.random.Generator,
        pitch_px: np.ndarray | None = None,
        roll_deg: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, H, W, 3) uint8 frames of cameras at arc lengths s (N,) and lateral offsets (N,).

        Layers far to near: background (sky, clouds, skyline), facades, ground, street
        furniture; then the camera's roll/pitch, blur, exposure and sensor noise.
        """
        cam = self.cam
        n = len(s)
        m = _MARGIN_PX
        facade = self.facade(cond.lit_fraction)
        background = _background_texture(rng, self._skyline, cond, cam)
        gain = cond.gain * (1.0 + cond.gain_drift * _smooth_unit(rng, s, periods_m=(60.0, 200.0)))
        luts = _exposure_luts(cond, gain)  # (N, 256, 3)
        noise_pos, noise_neg = _noise_pool(rng, cond.noise_std, (cam.height, cam.width))
        noise_idx = rng.integers(len(noise_pos), size=n)
        out = np.empty((n, cam.height, cam.width, 3), dtype=np.uint8)
        for i in range(n):
            depth_off = -lateral_m[i]  # camera further from the facades -> larger depths
            img = _planar(background, _SKYLINE_DEPTH_M + depth_off, s[i], cam)
            _over(img, _planar(facade, _FACADE_DEPTH_M + depth_off, s[i], cam))
            g0, ground = _ground(self.ground, _FACADE_DEPTH_M + depth_off, lateral_m[i], s[i], cam)
            img[g0:] = ground
            near = _planar(self.furniture, _FURNITURE_DEPTH_M + depth_off, s[i], cam)
            if near is not None:
                _over(img, near)
            if pitch_px is not None:
                rot = cv2.getRotationMatrix2D((cam.cx, cam.hy), float(roll_deg[i]), 1.0)
                rot[:, 2] += (-m, -m + float(pitch_px[i]))
                img = cv2.warpAffine(img, rot, (cam.width, cam.height), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REFLECT)
            else:
                img = img[m : m + cam.height, m : m + cam.width]
            if cond.blur_sigma > 0:
                img = cv2.GaussianBlur(img, (0, 0), cond.blur_sigma)
            img = cv2.LUT(np.ascontiguousarray(img), luts[i][None])  # exposure, per channel
            k = noise_idx[i]
            out[i] = cv2.subtract(cv2.add(img, noise_pos[k]), noise_neg[k])  # saturating
        return out


def _exposure_luts(cond: _Condition, gain: np.ndarray) -> np.ndarray:
    """(N, 256, 3) uint8 tables: scene value -> sensor value, per frame and channel."""
    v = np.arange(256, dtype=np.float64)[None, :, None] / 255.0  # (1, 256, 1)
    x = v * gain[:, None, None] * np.asarray(cond.cast)[None, None, :]  # (N, 256, 3)
    x = (x - 0.45) * cond.contrast + 0.45
    x = np.power(np.clip(x, 0.0, 1.0), cond.gamma) * 255.0
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def _noise_pool(rng: np.random.Generator, std: float, size: tuple[int, int], n: int = 48):
    """Gaussian sensor noise as (n, H, W, 3) uint8 positive and negative parts."""
    noise = rng.standard_normal((n, *size, 3), dtype=np.float32) * std
    pos = np.clip(np.rint(noise), 0, 255).astype(np.uint8)
    neg = np.clip(np.rint(-noise), 0, 255).astype(np.uint8)
    return pos, neg


def _over(img: np.ndarray, rgba: np.ndarray) -> None:
    """Alpha-composite an (H, W, 4) uint8 layer over img (H, W, 3) uint8 in place."""
    alpha = np.multiply(rgba[..., 3], 1.0 / 255.0, dtype=np.float32)
    rgb = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)
    img[:] = cv2.blendLinear(img, rgb, 1.0 - alpha, alpha)


def _planar(tex: _Texture, depth_m: float, s_cam: float, cam: _Camera) -> np.ndarray | None:
    """Render a vertical planar layer at ``depth_m`` as (Hr, Wr, C) uint8 (alpha 0 outside).

    Returns None for a layer with alpha whose view holds nothing opaque.
    """
    scale = depth_m / cam.f * tex.ppm  # texture pixels per render pixel
    col0 = (s_cam - tex.s0) * tex.ppm - cam.cx * scale  # texture column of render column 0
    row0 = (tex.top_m - _CAMERA_HEIGHT_M) * tex.ppm - cam.hy * scale
    hr, wr = cam.render_shape
    c0 = min(max(int(np.floor(col0)) - 1, 0), tex.image.shape[1] - 1)
    c1 = min(max(int(np.ceil(col0 + wr * scale)) + 2, c0 + 1), tex.image.shape[1])
    if tex.image.shape[2] == 4 and tex.any_alpha[c1] == tex.any_alpha[c0]:
        return None
    inv = np.array([[scale, 0.0, col0 - c0], [0.0, scale, row0]])  # render pixel -> texture pixel
    border = cv2.BORDER_CONSTANT if tex.image.shape[2] == 4 else cv2.BORDER_REPLICATE
    return cv2.warpAffine(tex.image[:, c0:c1], inv, (wr, hr),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=border, borderValue=0)


def _ground(tex: _Texture, facade_depth_m: float, lateral_m: float, s_cam: float, cam: _Camera):
    """Render the ground plane in front of the facades: (first row, (rows, Wr, 3) uint8)."""
    below = cam.rows > 0.5
    z = np.full_like(cam.rows, np.inf)
    z[below] = cam.f * _CAMERA_HEIGHT_M / cam.rows[below]  # depth of the ground seen by each row
    g0 = int(np.argmax(z < facade_depth_m))
    z = z[g0:]  # (Hg,)
    ell = lateral_m + z  # lateral coordinate of the ground point
    trow = (ell - _GROUND_NEAR_M) * tex.ppm  # texture row 0 = nearest
    tcol = (s_cam + cam.cols[None, :] * (z[:, None] / cam.f) - tex.s0) * tex.ppm  # (Hg, Wr)
    c0 = max(int(np.floor(tcol.min())) - 1, 0)
    c1 = min(int(np.ceil(tcol.max())) + 2, tex.image.shape[1])
    map_x = (tcol - c0).astype(np.float32)
    map_y = np.ascontiguousarray(np.broadcast_to(trow.astype(np.float32)[:, None], map_x.shape))
    img = cv2.remap(tex.image[:, c0:c1], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return g0, img


# --------------------------------------------------------------------------- content


def _random_block(rng: np.random.Generator) -> _Block:
    height = float(rng.choice([rng.uniform(4.5, 7.5), rng.uniform(7.5, 13.0)]))
    wall = _WALL_PALETTE[rng.integers(len(_WALL_PALETTE))] + rng.normal(0, 10, 3)
    glass = np.array([40, 55, 70]) + rng.normal(0, 12, 3)
    frame = [235, 235, 230] if rng.random() < 0.6 else [45, 40, 38]
    furniture = []
    length = float(rng.uniform(7.0, 14.0))
    for kind, p in ((0, 0.55), (1, 0.45), (2, 0.25)):  # lamp post, tree, sign
        if rng.random() < p:
            furniture.append((kind, float(rng.uniform(0.5, length - 0.5))))
    gap = float(rng.uniform(0.8, 2.5)) if rng.random() < 0.4 else 0.0
    window_w = float(rng.uniform(0.7, 1.6))
    return _Block(
        start_m=0.0,
        length_m=length,
        height_m=height,
        wall_rgb=tuple(np.clip(wall, 20, 245)),
        wall_kind=int(rng.integers(3)),
        floor_m=float(rng.uniform(2.8, 3.5)),
        window_w_m=window_w,
        window_h_m=float(rng.uniform(1.0, 1.7)),
        window_pitch_m=window_w + float(rng.uniform(0.6, 2.2)),
        glass_rgb=tuple(np.clip(glass, 10, 120)),
        frame_rgb=tuple(float(v) for v in frame),
        shop=bool(rng.random() < 0.4),
        sign_rgb=tuple(_SIGN_PALETTE[rng.integers(len(_SIGN_PALETTE))]),
        door_frac=float(rng.uniform(0.1, 0.9)),
        door_rgb=tuple(np.clip(rng.uniform(30, 200, 3), 0, 255)),
        gap_m=gap,
        gap_height_m=float(rng.uniform(3.0, 9.0)),
        furniture=tuple(furniture),
        texture_seed=int(rng.integers(2**31)),
        instance_seed=int(rng.integers(2**31)),
    )


def _copy_of(block: _Block, rng: np.random.Generator) -> _Block:
    """A look-alike copy of a motif block: same design, small differences."""
    wall = np.clip(np.asarray(block.wall_rgb) + rng.normal(0, 6, 3), 20, 245)
    door = block.door_rgb if rng.random() < 0.6 else tuple(rng.uniform(30, 200, 3))
    return replace(
        block,
        wall_rgb=tuple(wall),
        door_rgb=tuple(float(v) for v in door),
        instance_seed=int(rng.integers(2**31)),
    )


def _layout(rng: np.random.Generator, s_lo: float, s_hi: float, aliasing: float) -> list[_Block]:
    """Blocks covering [s_lo, s_hi]: unique blocks with repeated motifs interleaved."""
    span = s_hi - s_lo
    mean_block = 10.5 + 0.4 * 1.65  # mean length + mean gap
    n_inst = int(round(aliasing * span / (_MOTIF_BLOCKS * mean_block)))
    motifs: list[list[_Block]] = []
    order: list[int] = []
    if n_inst >= 2:
        n_motifs = max(1, int(round(n_inst / _MOTIF_COPIES)))
        motifs = [[_random_block(rng) for _ in range(_MOTIF_BLOCKS)] for _ in range(n_motifs)]
        order = [i % n_motifs for i in range(n_inst)]
        rng.shuffle(order)
        for i in range(1, len(order)):  # avoid the same motif twice in a row
            if order[i] == order[i - 1]:
                j = next((j for j in range(len(order)) if order[j] != order[i]
                          and (j == 0 or order[j - 1] != order[i])
                          and (j + 1 >= len(order) or order[j + 1] != order[i])), None)
                if j is not None:
                    order[i], order[j] = order[j], order[i]
    # Unique-block budget before each motif instance (and after the last).
    unique_m = max(span - n_inst * _MOTIF_BLOCKS * mean_block, 0.0)
    shares = rng.dirichlet(np.full(len(order) + 1, 2.0)) * unique_m
    blocks: list[_Block] = []
    s = s_lo

    def put(b: _Block) -> None:
        nonlocal s
        blocks.append(replace(b, start_m=s))
        s += b.length_m + b.gap_m

    for k in range(len(order) + 1):
        target = s + shares[k]
        put(_random_block(rng))  # at least one unique block between motifs
        while s < target - 5.0 and s < s_hi:
            put(_random_block(rng))
        if k < len(order):
            for b in motifs[order[k]]:
                put(_copy_of(b, rng))
    while s < s_hi:
        put(_random_block(rng))
    return blocks


def _noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """(h, w) float32 smooth noise, unit-ish std, with features about ``cell`` px wide."""
    gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


def _facade_texture(blocks: list[_Block], cam: _Camera, lit_fraction: float) -> _Texture:
    ppm = 1.5 * cam.f / _FACADE_DEPTH_M
    s0 = blocks[0].start_m
    s1 = blocks[-1].start_m + blocks[-1].length_m + blocks[-1].gap_m
    ht, wt = int(np.ceil(_FACADE_TOP_M * ppm)), int(np.ceil((s1 - s0) * ppm)) + 1
    rgb = np.zeros((ht, wt, 3), dtype=np.float32)
    alpha = np.zeros((ht, wt), dtype=np.float32)

    def px(s_m: float) -> int:
        return int(round((s_m - s0) * ppm))

    def py(h_m: float) -> int:
        return int(round((_FACADE_TOP_M - h_m) * ppm))

    def rect(a, s_a, s_b, h_a, h_b, colour):
        colour = tuple(float(c) for c in np.atleast_1d(colour))
        cv2.rectangle(a, (px(s_a), py(h_b)), (px(s_b) - 1, py(h_a) - 1), colour, thickness=-1)

    for b in blocks:
        tex_rng = np.random.default_rng(b.texture_seed)
        inst_rng = np.random.default_rng(b.instance_seed)
        x0, x1 = px(b.start_m), px(b.start_m + b.length_m)
        y0, y1 = py(b.height_m), py(0.0)
        w, h = x1 - x0, y1 - y0
        wall = np.asarray(b.wall_rgb, dtype=np.float32)
        shade = 12.0 * _noise(tex_rng, h, w, 1.2 * ppm) + 5.0 * _noise(tex_rng, h, w, 1.0)
        patch = wall[None, None, :] + shade[..., None]
        if b.wall_kind in (1, 2):
            course = 0.5 if b.wall_kind == 1 else 0.3
            lines = (np.arange(h) % max(2, int(round(course * ppm)))) == 0
            patch[lines] *= 0.8
        vertical = np.linspace(1.0, 0.9, h, dtype=np.float32)  # weathering towards the ground
        rgb[y0:y1, x0:x1] = patch * vertical[:, None, None]
        alpha[y0:y1, x0:x1] = 1.0
        # Cornice.
        rect(rgb, b.start_m, b.start_m + b.length_m, b.height_m - 0.35, b.height_m, tuple(wall * 0.6))
        # Ground floor: shop front with a sign band, or a door.
        if b.shop:
            rect(rgb, b.start_m + 0.4, b.start_m + b.length_m - 0.4, 2.55, 3.05, b.sign_rgb)
            for k in range(int(tex_rng.integers(3, 8))):  # lettering
                c = b.start_m + 1.0 + k * 0.6
                if c + 0.4 < b.start_m + b.length_m - 0.6:
                    rect(rgb, c, c + 0.4, 2.65, 2.95, (245, 245, 240))
            rect(rgb, b.start_m + 0.6, b.start_m + b.length_m - 0.6, 0.3, 2.35, b.frame_rgb)
            lit = inst_rng.random() < lit_fraction
            rect(rgb, b.start_m + 0.7, b.start_m + b.length_m - 0.7, 0.4, 2.25,
                 (250, 225, 160) if lit else b.glass_rgb)
        door_s = b.start_m + 0.5 + b.door_frac * (b.length_m - 2.0)
        rect(rgb, door_s, door_s + 1.0, 0.0, 2.15, b.door_rgb)
        # Window grid on the upper floors.
        n_cols = int((b.length_m - 1.0) // b.window_pitch_m)
        first = b.start_m + (b.length_m - n_cols * b.window_pitch_m + b.window_pitch_m - b.window_w_m) / 2
        floor = 1
        while (floor + 1) * b.floor_m - 0.3 < b.height_m:
            sill = floor * b.floor_m + 0.8
            for k in range(n_cols):
                ws = first + k * b.window_pitch_m
                lit = inst_rng.random() < lit_fraction
                blind = inst_rng.random() * 0.6
                glass = np.asarray(b.glass_rgb) * (1.0 + 0.6 * tex_rng.random())
                rect(rgb, ws - 0.08, ws + b.window_w_m + 0.08, sill - 0.08, sill + b.window_h_m + 0.08, b.frame_rgb)
                rect(rgb, ws, ws + b.window_w_m, sill, sill + b.window_h_m,
                     (250, 215, 140) if lit else tuple(glass))
                if not lit and blind > 0.15:
                    rect(rgb, ws, ws + b.window_w_m, sill + b.window_h_m * (1 - blind),
                         sill + b.window_h_m, tuple(wall * 0.85 + 30))
            floor += 1
        # Alley after the block: a recessed, darker wall.
        if b.gap_m > 0:
            g0, g1 = b.start_m + b.length_m, b.start_m + b.length_m + b.gap_m
            rect(rgb, g0, g1, 0.0, b.gap_height_m, tuple(wall * 0.35))
            rect(alpha, g0, g1, 0.0, b.gap_height_m, 1.0)
    rgb = cv2.GaussianBlur(rgb, (0, 0), 0.5)
    image = np.dstack([np.clip(rgb, 0, 255), alpha * 255.0]).astype(np.uint8)
    return _Texture(image, ppm, s0, _FACADE_TOP_M)


def _furniture_texture(s_lo: float, s_hi: float, cam: _Camera, blocks: list[_Block]) -> _Texture:
    ppm = 1.2 * cam.f / _FURNITURE_DEPTH_M
    ht, wt = int(np.ceil(_FURNITURE_TOP_M * ppm)), int(np.ceil((s_hi - s_lo) * ppm)) + 1
    rgba = np.zeros((ht, wt, 4), dtype=np.uint8)

    def px(s_m):
        return int(round((s_m - s_lo) * ppm))

    def py(h_m):
        return int(round((_FURNITURE_TOP_M - h_m) * ppm))

    for b in blocks:
        tex_rng = np.random.default_rng(b.texture_seed + 1)
        for kind, off in b.furniture:
            s = b.start_m + off
            if kind == 0:  # lamp post
                cv2.rectangle(rgba, (px(s - 0.07), py(6.0)), (px(s + 0.07), py(0.0)), (55, 60, 62, 255), -1)
                cv2.rectangle(rgba, (px(s - 0.9), py(6.05)), (px(s + 0.07), py(5.9)), (55, 60, 62, 255), -1)
                cv2.rectangle(rgba, (px(s - 1.0), py(5.95)), (px(s - 0.6), py(5.75)), (225, 225, 200, 255), -1)
            elif kind == 1:  # tree
                cv2.rectangle(rgba, (px(s - 0.14), py(2.8)), (px(s + 0.14), py(0.0)), (85, 60, 40, 255), -1)
                r = tex_rng.uniform(1.2, 1.8)
                green = (int(tex_rng.uniform(50, 90)), int(tex_rng.uniform(100, 140)), int(tex_rng.uniform(40, 70)), 255)
                cv2.ellipse(rgba, (px(s), py(2.8 + r * 0.9)), (int(r * ppm), int(r * 0.9 * ppm)), 0, 0, 360, green, -1)
                for _ in range(6):  # clumps of leaves
                    dx, dy = tex_rng.uniform(-r * 0.7, r * 0.7, 2)
                    shade = tuple(int(c * tex_rng.uniform(0.7, 1.2)) for c in green[:3]) + (255,)
                    cv2.circle(rgba, (px(s + dx), py(2.8 + r * 0.9 + dy)), int(r * 0.45 * ppm), shade, -1)
            else:  # road sign on a post
                cv2.rectangle(rgba, (px(s - 0.04), py(2.6)), (px(s + 0.04), py(0.0)), (150, 150, 150, 255), -1)
                colour = _SIGN_PALETTE[tex_rng.integers(len(_SIGN_PALETTE))]
                cv2.rectangle(rgba, (px(s - 0.35), py(2.9)), (px(s + 0.35), py(2.2)),
                              tuple(int(c) for c in colour) + (255,), -1)
                cv2.rectangle(rgba, (px(s - 0.25), py(2.65)), (px(s + 0.25), py(2.45)), (240, 240, 240, 255), -1)
    return _Texture(rgba, ppm, s_lo, _FURNITURE_TOP_M)


def _ground_texture(rng: np.random.Generator, s_lo: float, s_hi: float, cam: _Camera, blocks) -> _Texture:
    """Ground seen from above: rows = lateral coordinate from ``_GROUND_NEAR_M`` out to the facades."""
    ppm = cam.f / 5.0
    far = _FACADE_DEPTH_M + 0.5
    ht, wt = int(np.ceil((far - _GROUND_NEAR_M) * ppm)), int(np.ceil((s_hi - s_lo) * ppm)) + 1
    ell = _GROUND_NEAR_M + np.arange(ht) / ppm  # (Ht,) lateral coordinate of each row
    s = s_lo + np.arange(wt) / ppm  # (Wt,)
    base = np.empty((ht, 3), dtype=np.float32)
    base[:] = (78, 80, 84)  # asphalt
    base[(ell >= _KERB_M) & (ell < _KERB_M + 0.2)] = (175, 172, 165)  # kerb stone
    base[ell >= _KERB_M + 0.2] = (160, 150, 135)  # paving
    img = np.broadcast_to(base[:, None, :], (ht, wt, 3)).copy()
    img += (10.0 * _noise(rng, ht, wt, 0.8 * ppm) + 4.0 * _noise(rng, ht, wt, 2.0))[..., None]
    # Dashed edge line: 3 m dashes every 9 m.
    line = (np.abs(ell - _EDGE_LINE_M) < 0.08)[:, None] & ((s % 9.0) < 3.0)[None, :]
    img[line] = (215, 215, 205)
    # Paving joints every 0.6 m (both directions).
    pave = ell >= _KERB_M + 0.2
    joints = (((ell - _KERB_M) % 0.6) < 0.04)[:, None] | ((s % 0.6) < 0.04)[None, :]
    img[pave[:, None] & joints] *= 0.82
    # Dark patches at the door of each block (its entrance step), shared by motif copies.
    for b in blocks:
        door_s = b.start_m + 0.5 + b.door_frac * (b.length_m - 2.0)
        c0, c1 = int((door_s - s_lo) * ppm), int((door_s + 1.0 - s_lo) * ppm)
        r0 = int((_FACADE_DEPTH_M - 0.6 - _GROUND_NEAR_M) * ppm)
        img[r0:, max(c0, 0) : max(c1, 0)] *= 0.7
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    return _Texture(np.clip(img, 0, 255).astype(np.uint8), ppm, s_lo, 0.0)


def _skyline_boxes(rng: np.random.Generator, s_lo: float, s_hi: float) -> np.ndarray:
    """(n, 4) distant buildings: start_m, end_m, height_m, grey level."""
    boxes = []
    s = s_lo
    while s < s_hi:
        w = rng.uniform(6.0, 30.0)
        h = rng.uniform(4.0, 28.0) if rng.random() < 0.8 else 0.0
        boxes.append((s, s + w, h, rng.uniform(115, 160)))
        s += w
    return np.asarray(boxes)


def _background_texture(rng: np.random.Generator, boxes: np.ndarray, cond: _Condition, cam: _Camera) -> _Texture:
    """Sky (gradient by elevation, clouds differing per traverse) behind a hazy skyline, at 60 m."""
    ppm = 1.5 * cam.f / _SKYLINE_DEPTH_M
    top_m = _CAMERA_HEIGHT_M + (cam.hy + 2) * (_SKYLINE_DEPTH_M + 4.0) / cam.f
    s_lo, s_hi = boxes[0, 0], boxes[-1, 1]
    ht, wt = int(np.ceil((top_m + 2.0) * ppm)), int(np.ceil((s_hi - s_lo) * ppm)) + 1
    height_m = top_m - np.arange(ht) / ppm  # (Ht,)
    elev = np.clip(np.arctan2(height_m - _CAMERA_HEIGHT_M, _SKYLINE_DEPTH_M) / (np.pi / 2), 0, 1)
    top = np.asarray(cond.sky_top, dtype=np.float32)
    hor = np.asarray(cond.sky_horizon, dtype=np.float32)
    sky = hor + (top - hor) * np.sqrt(elev.astype(np.float32))[:, None]  # (Ht, 3)
    img = np.broadcast_to(sky[:, None, :], (ht, wt, 3)).copy()
    clouds = _noise(rng, ht, wt, 12.0 * ppm)
    cover = np.clip((clouds - 0.3) * 1.5, 0.0, 0.9) * (elev > 0.05)[:, None]
    img = img * (1 - cover[..., None]) + np.asarray(cond.cloud_rgb, dtype=np.float32) * cover[..., None]
    haze = np.asarray(cond.sky_horizon, dtype=np.float32)
    for s0, s1, h, grey in boxes:
        if h <= 0:
            continue
        x0, x1 = int((s0 - s_lo) * ppm), int((s1 - s_lo) * ppm)
        y0 = int((top_m - h) * ppm)
        colour = 0.55 * np.array([grey - 10, grey, grey + 12]) + 0.45 * haze  # aerial perspective
        img[y0:, x0:x1] = colour
    return _Texture(np.clip(img, 0, 255).astype(np.uint8), ppm, s_lo, top_m)


def _write_atomic(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
