"""Textures of the demo route's layers: facades, street furniture, ground, and sky with skyline.

Each texture is drawn once per route (the sky once per traverse, its clouds and colours
differing) in metres along the street, at 1.2 to 1.5 texture pixels per rendered
pixel at its depth, so the camera can project it from any position. Facades: wall
colour with smooth shading and courses (brick, siding), cornice, shop front with a
sign and lettering or a door, a window grid whose windows may be lit or half covered
by a blind, and dark alleys between blocks. Furniture: lamp posts, trees and road
signs at the kerb. Ground: asphalt with a dashed edge line, kerb, paving with joints,
darker entrance steps at the doors. Background: a sky graded by elevation with
clouds, behind a hazy skyline of distant buildings (aerial perspective).

Patterns drawn from a block's ``texture_seed`` are shared by the copies of a motif;
those drawn from its ``instance_seed`` (lit windows, blinds) differ between copies.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from mspr_torch.data.synthetic.camera import (
    CAMERA_HEIGHT_M,
    FACADE_DEPTH_M,
    FURNITURE_DEPTH_M,
    GROUND_NEAR_M,
    SKYLINE_DEPTH_M,
    Camera,
    Texture,
)
from mspr_torch.data.synthetic.conditions import Condition

if TYPE_CHECKING:
    from mspr_torch.data.synthetic.world import Block

_KERB_M = 6.3  # lateral coordinates, metres
_EDGE_LINE_M = 5.9
_FACADE_TOP_M = 14.0  # heights of the top rows, metres
_FURNITURE_TOP_M = 7.5

#: Wall colours (RGB): brick, sandstone, render, concrete, painted.
WALL_PALETTE = np.array(
    [
        [150, 72, 58], [176, 96, 70], [196, 170, 128], [214, 196, 160], [226, 222, 210],
        [150, 150, 146], [110, 112, 118], [120, 140, 160], [170, 190, 170], [200, 160, 150],
        [90, 70, 60], [236, 210, 150],
    ],
    dtype=np.float64,
)
#: Colours (RGB) of shop signs and road signs.
SIGN_PALETTE = np.array(
    [[200, 30, 40], [30, 80, 170], [30, 140, 70], [230, 180, 20], [120, 40, 140], [230, 110, 20]],
    dtype=np.float64,
)


def facade_texture(blocks: list[Block], cam: Camera, lit_fraction: float) -> Texture:
    """The building fronts of the street at ``FACADE_DEPTH_M``.

    Args:
        blocks: the street's blocks, in order along it.
        cam: the camera (its focal length sets the resolution).
        lit_fraction: probability that a window or shop front is lit.

    Returns:
        RGBA Texture from the first block's start to the last block's alley end;
        alpha 0 above the roofs and the alleys' walls.
    """
    ppm = 1.5 * cam.f / FACADE_DEPTH_M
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
        rect(rgb, b.door_m, b.door_m + 1.0, 0.0, 2.15, b.door_rgb)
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
    return Texture(image, ppm, s0, _FACADE_TOP_M)


def furniture_texture(s_lo: float, s_hi: float, cam: Camera, blocks: list[Block]) -> Texture:
    """The street furniture of every block (lamp posts, trees, signs) at ``FURNITURE_DEPTH_M``.

    Args:
        s_lo: arc length where the texture starts, metres. s_hi: where it ends.
        cam: the camera (its focal length sets the resolution).
        blocks: the street's blocks; each places its ``furniture`` from its start.

    Returns:
        RGBA Texture, alpha 0 between the pieces.
    """
    ppm = 1.2 * cam.f / FURNITURE_DEPTH_M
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
                colour = SIGN_PALETTE[tex_rng.integers(len(SIGN_PALETTE))]
                cv2.rectangle(rgba, (px(s - 0.35), py(2.9)), (px(s + 0.35), py(2.2)),
                              tuple(int(c) for c in colour) + (255,), -1)
                cv2.rectangle(rgba, (px(s - 0.25), py(2.65)), (px(s + 0.25), py(2.45)), (240, 240, 240, 255), -1)
    return Texture(rgba, ppm, s_lo, _FURNITURE_TOP_M)


def ground_texture(
    rng: np.random.Generator, s_lo: float, s_hi: float, cam: Camera, blocks: list[Block]
) -> Texture:
    """The ground seen from above, from ``GROUND_NEAR_M`` out to the facades.

    Args:
        rng: draws the asphalt and paving grain.
        s_lo: arc length where the texture starts, metres. s_hi: where it ends.
        cam: the camera (its focal length sets the resolution).
        blocks: the street's blocks (their doors have darker entrance steps).

    Returns:
        RGB Texture whose rows are lateral coordinates, row 0 at ``GROUND_NEAR_M``.
    """
    ppm = cam.f / 5.0
    far = FACADE_DEPTH_M + 0.5
    ht, wt = int(np.ceil((far - GROUND_NEAR_M) * ppm)), int(np.ceil((s_hi - s_lo) * ppm)) + 1
    ell = GROUND_NEAR_M + np.arange(ht) / ppm  # (Ht,) lateral coordinate of each row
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
        c0, c1 = int((b.door_m - s_lo) * ppm), int((b.door_m + 1.0 - s_lo) * ppm)
        r0 = int((FACADE_DEPTH_M - 0.6 - GROUND_NEAR_M) * ppm)
        img[r0:, max(c0, 0) : max(c1, 0)] *= 0.7
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    return Texture(np.clip(img, 0, 255).astype(np.uint8), ppm, s_lo, 0.0)


def background_texture(
    rng: np.random.Generator, boxes: np.ndarray, cond: Condition, cam: Camera
) -> Texture:
    """Sky (graded by elevation, clouds differing per traverse) behind a hazy skyline.

    Args:
        rng: draws the clouds.
        boxes: (n, 4) distant buildings, one row each: start_m, end_m, height_m, grey level.
        cond: the traverse's condition (sky and cloud colours).
        cam: the camera (its focal length and horizon row set the size).

    Returns:
        RGB Texture at ``SKYLINE_DEPTH_M`` from the first box's start to the last one's end.
    """
    ppm = 1.5 * cam.f / SKYLINE_DEPTH_M
    top_m = CAMERA_HEIGHT_M + (cam.hy + 2) * (SKYLINE_DEPTH_M + 4.0) / cam.f
    s_lo, s_hi = boxes[0, 0], boxes[-1, 1]
    ht, wt = int(np.ceil((top_m + 2.0) * ppm)), int(np.ceil((s_hi - s_lo) * ppm)) + 1
    height_m = top_m - np.arange(ht) / ppm  # (Ht,)
    elev = np.clip(np.arctan2(height_m - CAMERA_HEIGHT_M, SKYLINE_DEPTH_M) / (np.pi / 2), 0, 1)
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
    return Texture(np.clip(img, 0, 255).astype(np.uint8), ppm, s_lo, top_m)


def _noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """(h, w) float32 smooth noise, unit-ish std, with features about ``cell`` px wide."""
    gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
