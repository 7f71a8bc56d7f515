"""The demo route's world: a street of building blocks along a smooth planar path.

The street is 1-D: building blocks side by side (wall colour and texture, window grid,
doors, shop fronts with signs, alleys), street furniture at the kerb (lamp posts, trees,
signs), a ground plane, a hazy skyline far behind and a sky. Its path turns smoothly,
the heading staying within +-60 degrees of a random direction, so the path never comes
back near itself. A fraction ``aliasing`` of the street is made of a few motifs of two blocks,
each repeated about four times with small differences (wall colour jitter, door
colours, lit windows), between unique blocks: a single frame inside a motif is
ambiguous, a long enough window of frames is not.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from mspr_torch.data.synthetic.camera import FACADE_DEPTH_M, Camera, Layers, Texture, render_frames
from mspr_torch.data.synthetic.conditions import Condition
from mspr_torch.data.synthetic.textures import (
    SIGN_PALETTE,
    WALL_PALETTE,
    background_texture,
    facade_texture,
    furniture_texture,
    ground_texture,
)

_MAX_HEADING_DEG = 60.0
_MOTIF_BLOCKS = 2
_MOTIF_COPIES = 4


@dataclass(frozen=True)
class Block:
    """One building block of the street, with the alley and street furniture after it.

    Attributes:
        start_m: arc length of its left edge, metres.
        length_m: frontage, metres. height_m: height, metres.
        wall_rgb: wall colour, RGB 0..255.
        wall_kind: 0 plain render, 1 brick courses, 2 horizontal siding.
        floor_m: height of one floor, metres.
        window_w_m, window_h_m: window size, metres. window_pitch_m: spacing of window columns.
        glass_rgb, frame_rgb: colours of the glass and of the window frames.
        shop: a shop front with a sign band on the ground floor. sign_rgb: its colour.
        door_frac: where the door stands along the frontage, 0..1. door_rgb: its colour.
        gap_m: width of the alley after the block (0: none). gap_height_m: its back wall's height.
        furniture: (kind, offset from ``start_m`` in metres) of each piece at the kerb;
            kind 0 lamp post, 1 tree, 2 road sign.
        texture_seed: seed of the block's patterns, shared by the copies of a motif.
        instance_seed: seed of what differs between copies (lit windows, blinds).
    """

    start_m: float
    length_m: float
    height_m: float
    wall_rgb: tuple[float, float, float]
    wall_kind: int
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
    furniture: tuple[tuple[int, float], ...]
    texture_seed: int
    instance_seed: int

    @property
    def door_m(self) -> float:
        """Arc length of the door's left edge (the door is 1 m wide), metres."""
        return self.start_m + 0.5 + self.door_frac * (self.length_m - 2.0)


def smooth_unit(
    rng: np.random.Generator, t: np.ndarray, periods_m: tuple[float, float], positive: bool = False
) -> np.ndarray:
    """A smooth random signal of ``t``: three sinusoids, stretched to use the whole range.

    Args:
        rng: draws the sinusoids.
        t: (N,) where to sample it (arc lengths in metres, or frame indices).
        periods_m: (low, high) range of the periods, in the unit of ``t``.
        positive: return values in [0, 1] instead of [-1, 1].

    Returns:
        (N,) float64 values in [-1, 1], or [0, 1] with ``positive``.
    """
    x = _sinusoids(rng, periods_m, (0.5, 1.0))(t)  # in [-1, 1]
    x = np.clip(1.6 * x, -1.0, 1.0)  # use the whole range
    return 0.5 * (x + 1.0) if positive else x


class World:
    """The street: its blocks, its path and its textures; renders traverses along it.

    Build it with :meth:`generate`.
    """

    def __init__(
        self,
        cam: Camera,
        blocks: list[Block],
        heading: Callable[[np.ndarray], np.ndarray],
        path_s: np.ndarray,
        path_xy: np.ndarray,
        ground: Texture,
        furniture: Texture,
        skyline: np.ndarray,
    ) -> None:
        self.cam = cam
        self.blocks = blocks
        self.ground = ground
        self.furniture = furniture
        self._heading = heading
        self._path_s = path_s
        self._path_xy = path_xy
        self._skyline = skyline
        self._facades: dict[float, Texture] = {}

    @staticmethod
    def generate(rng: np.random.Generator, route_m: float, cam: Camera, aliasing: float) -> World:
        """A random street long enough for a route of ``route_m`` metres seen by ``cam``.

        Args:
            rng: draws the blocks, the path, the ground and the skyline, in that order.
            route_m: length of the reference traverse, starting at arc length 0.
            cam: the camera (what it sees beyond both ends of the route is built too).
            aliasing: fraction (0..0.9) of the street made of repeated motifs.

        Returns:
            The World.
        """
        view_m = cam.cols.max() * (FACADE_DEPTH_M + 3.0) / cam.f + 2.0
        s_lo, s_hi = -view_m - 5.0, route_m + view_m + 5.0
        blocks = _layout(rng, s_lo, s_hi, aliasing)

        # Path: heading a smooth function of arc length within +-60 degrees of h0.
        turns = _sinusoids(rng, (120.0, 500.0), (0.4, 1.0))
        h0 = rng.uniform(-np.pi, np.pi)

        def heading(s: np.ndarray) -> np.ndarray:
            return h0 + np.deg2rad(_MAX_HEADING_DEG) * np.tanh(turns(s) * 1.5)

        path_s = np.arange(s_lo, s_hi + 0.1, 0.1)
        h = heading(path_s)
        steps = 0.1 * np.stack([np.cos(h), np.sin(h)], axis=1)  # (n, 2)
        xy = np.concatenate([[[0.0, 0.0]], np.cumsum(steps[:-1], axis=0)])
        xy -= xy[np.searchsorted(path_s, 0.0)]  # reference start at the origin

        ground = ground_texture(rng, s_lo, s_hi, cam, blocks)
        furniture = furniture_texture(s_lo, s_hi, cam, blocks)
        skyline = _skyline_boxes(rng, s_lo - 80.0, s_hi + 80.0)
        return World(cam, blocks, heading, path_s, xy, ground, furniture, skyline)

    def position(self, s: np.ndarray, lateral_m: np.ndarray) -> np.ndarray:
        """Positions of cameras on the street.

        Args:
            s: (N,) arc lengths, metres.
            lateral_m: (N,) offsets towards the facades, metres.

        Returns:
            (N, 2) positions in metres, the reference start at the origin.
        """
        x = np.interp(s, self._path_s, self._path_xy[:, 0])
        y = np.interp(s, self._path_s, self._path_xy[:, 1])
        h = self._heading(s)
        normal = np.stack([-np.sin(h), np.cos(h)], axis=1)  # towards the facades
        return np.stack([x, y], axis=1) + lateral_m[:, None] * normal

    def facade(self, lit_fraction: float) -> Texture:
        """The facade texture with windows lit at ``lit_fraction`` (drawn once per value)."""
        if lit_fraction not in self._facades:
            self._facades[lit_fraction] = facade_texture(self.blocks, self.cam, lit_fraction)
        return self._facades[lit_fraction]

    def render(
        self,
        s: np.ndarray,
        lateral_m: np.ndarray,
        cond: Condition,
        rng: np.random.Generator,
        pitch_px: np.ndarray | None = None,
        roll_deg: np.ndarray | None = None,
    ) -> np.ndarray:
        """Frames of one traverse (see :func:`~mspr_torch.data.synthetic.camera.render_frames`).

        Args:
            s: (N,) arc lengths, metres.
            lateral_m: (N,) offsets towards the facades, metres.
            cond: the traverse's condition.
            rng: the traverse's generator: clouds, slow exposure drift, sensor noise.
            pitch_px: (N,) pitch in pixels, or None for a level camera.
            roll_deg: (N,) roll in degrees; given together with ``pitch_px``.

        Returns:
            (N, H, W, 3) uint8 RGB frames.
        """
        facade = self.facade(cond.lit_fraction)
        background = background_texture(rng, self._skyline, cond, self.cam)
        gain = cond.gain * (1.0 + cond.gain_drift * smooth_unit(rng, s, periods_m=(60.0, 200.0)))
        layers = Layers(background, facade, self.ground, self.furniture)
        return render_frames(self.cam, layers, s, lateral_m, cond, gain, rng, pitch_px, roll_deg)


def _sinusoids(
    rng: np.random.Generator, periods: tuple[float, float], amplitudes: tuple[float, float]
) -> Callable[[np.ndarray], np.ndarray]:
    """A random function in [-1, 1]: three sinusoids over the sum of their amplitudes."""
    period = rng.uniform(*periods, size=3)
    phase = rng.uniform(0, 2 * np.pi, size=3)
    amp = rng.uniform(*amplitudes, size=3)

    def signal(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)[None]  # (N,) -> (1, N)
        x = (amp[:, None] * np.sin(2 * np.pi * t / period[:, None] + phase[:, None])).sum(0)
        return x / amp.sum()

    return signal


def _random_block(rng: np.random.Generator) -> Block:
    height = float(rng.choice([rng.uniform(4.5, 7.5), rng.uniform(7.5, 13.0)]))
    wall = WALL_PALETTE[rng.integers(len(WALL_PALETTE))] + rng.normal(0, 10, 3)
    glass = np.array([40, 55, 70]) + rng.normal(0, 12, 3)
    frame = [235, 235, 230] if rng.random() < 0.6 else [45, 40, 38]
    furniture = []
    length = float(rng.uniform(7.0, 14.0))
    for kind, p in ((0, 0.55), (1, 0.45), (2, 0.25)):  # lamp post, tree, sign
        if rng.random() < p:
            furniture.append((kind, float(rng.uniform(0.5, length - 0.5))))
    gap = float(rng.uniform(0.8, 2.5)) if rng.random() < 0.4 else 0.0
    window_w = float(rng.uniform(0.7, 1.6))
    return Block(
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
        sign_rgb=tuple(SIGN_PALETTE[rng.integers(len(SIGN_PALETTE))]),
        door_frac=float(rng.uniform(0.1, 0.9)),
        door_rgb=tuple(np.clip(rng.uniform(30, 200, 3), 0, 255)),
        gap_m=gap,
        gap_height_m=float(rng.uniform(3.0, 9.0)),
        furniture=tuple(furniture),
        texture_seed=int(rng.integers(2**31)),
        instance_seed=int(rng.integers(2**31)),
    )


def _copy_of(block: Block, rng: np.random.Generator) -> Block:
    """A look-alike copy of a motif block: same design, small differences."""
    wall = np.clip(np.asarray(block.wall_rgb) + rng.normal(0, 6, 3), 20, 245)
    door = block.door_rgb if rng.random() < 0.6 else tuple(rng.uniform(30, 200, 3))
    return replace(
        block,
        wall_rgb=tuple(wall),
        door_rgb=tuple(float(v) for v in door),
        instance_seed=int(rng.integers(2**31)),
    )


def _layout(rng: np.random.Generator, s_lo: float, s_hi: float, aliasing: float) -> list[Block]:
    """Blocks covering [s_lo, s_hi]: unique blocks with repeated motifs interleaved."""
    span = s_hi - s_lo
    mean_block = 10.5 + 0.4 * 1.65  # mean length + mean gap
    n_inst = int(round(aliasing * span / (_MOTIF_BLOCKS * mean_block)))
    motifs: list[list[Block]] = []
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
    blocks: list[Block] = []
    s = s_lo

    def put(b: Block) -> None:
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
