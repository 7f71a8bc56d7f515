"""The demo route's camera: a pinhole looking sideways at the street, rendering it layer by layer.

The camera has a 60 degree horizontal field of view and stands 1.6 m high; the facades
are 12 m away, so one frame sees about 14 m of facade. Each vertical layer (sky and
skyline, facades, street furniture) is a texture in metres projected from its depth,
so nearer layers move faster across the image (parallax); the ground is a true plane,
each image row looking at the ground point of its depth. A lateral offset of the
camera adds to every depth and so changes the scale of every layer. After the layers
come the camera's roll and pitch (query only), blur, exposure and sensor noise of the
traverse's :class:`~mspr_torch.data.synthetic.conditions.Condition`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mspr_torch.data.synthetic.conditions import Condition

# Street cross-section in metres, lateral coordinate measured from the reference camera
# track towards the facades.
CAMERA_HEIGHT_M = 1.6
FACADE_DEPTH_M = 12.0
FURNITURE_DEPTH_M = 6.8
SKYLINE_DEPTH_M = 60.0
GROUND_NEAR_M = 2.0  # nearest lateral coordinate the ground texture covers

_HORIZON_FRAC = 0.66  # horizon row as a fraction of the image height
_FOV_DEG = 60.0  # horizontal field of view
_MARGIN_PX = 4  # extra border rendered for the query's roll/pitch warp


@dataclass(frozen=True)
class Camera:
    """Pinhole camera looking sideways at the facades; the render size includes a margin.

    Attributes:
        height: H of the output frames. width: W of the output frames.
        f: focal length, pixels.
        cx: column of the optical axis in the render.
        hy: horizon row in the render.
        cols: (Wr,) column offsets from ``cx``, Wr = W + 2 * margin.
        rows: (Hr,) row offsets from the horizon (down positive), Hr = H + 2 * margin.
    """

    height: int
    width: int
    f: float
    cx: float
    hy: float
    cols: np.ndarray
    rows: np.ndarray

    @staticmethod
    def make(height: int, width: int) -> Camera:
        """The camera whose frames are ``height`` x ``width`` pixels."""
        m = _MARGIN_PX
        f = width / 2.0 / np.tan(np.deg2rad(_FOV_DEG / 2))
        cx = m + (width - 1) / 2.0
        hy = m + _HORIZON_FRAC * height
        cols = (np.arange(width + 2 * m) - cx).astype(np.float64)
        rows = (np.arange(height + 2 * m) - hy).astype(np.float64)
        return Camera(height, width, f, cx, hy, cols, rows)

    @property
    def render_shape(self) -> tuple[int, int]:
        """(Hr, Wr), the rendered size before the margin is cut off."""
        return len(self.rows), len(self.cols)


@dataclass
class Texture:
    """A layer's image in metres: column = (s - s0) * ppm, row = (top_m - height_m) * ppm.

    The ground's rows are lateral coordinates instead, row 0 at ``GROUND_NEAR_M``.

    Attributes:
        image: (Ht, Wt, C) uint8, RGB or RGBA (C = 4: alpha 0 where the layer is empty).
        ppm: texture pixels per metre.
        s0: arc length of column 0, metres.
        top_m: height of row 0, metres.
        any_alpha: RGBA only: (Wt + 1,) running count of the columns holding anything
            opaque, so that a view of empty columns can be skipped.
    """

    image: np.ndarray
    ppm: float
    s0: float
    top_m: float

    def __post_init__(self) -> None:
        if self.image.shape[2] == 4:
            self.any_alpha = np.concatenate([[0], np.cumsum(self.image[..., 3].max(axis=0) > 0)])


@dataclass(frozen=True)
class Layers:
    """The textures of one traverse, far to near (the ground is drawn over the facades).

    Attributes:
        background: RGB sky, clouds and skyline at ``SKYLINE_DEPTH_M``.
        facade: RGBA building fronts at ``FACADE_DEPTH_M``.
        ground: RGB ground plane seen from above.
        furniture: RGBA lamp posts, trees and signs at ``FURNITURE_DEPTH_M``.
    """

    background: Texture
    facade: Texture
    ground: Texture
    furniture: Texture


def render_frames(
    cam: Camera,
    layers: Layers,
    s: np.ndarray,
    lateral_m: np.ndarray,
    cond: Condition,
    gain: np.ndarray,
    rng: np.random.Generator,
    pitch_px: np.ndarray | None = None,
    roll_deg: np.ndarray | None = None,
) -> np.ndarray:
    """Frames of cameras at arc lengths ``s`` and lateral offsets ``lateral_m``.

    Layers far to near: background, facades, ground, street furniture; then the
    camera's roll/pitch, blur, exposure and sensor noise.

    Args:
        cam: the camera.
        layers: the traverse's textures.
        s: (N,) arc lengths along the street, metres.
        lateral_m: (N,) lateral offsets, metres (negative: further from the facades).
        cond: the traverse's condition (blur, exposure, noise).
        gain: (N,) exposure gain of each frame.
        rng: draws the sensor noise.
        pitch_px: (N,) pitch as a vertical shift in pixels, or None for a level camera.
        roll_deg: (N,) roll in degrees; given together with ``pitch_px``.

    Returns:
        (N, H, W, 3) uint8 RGB frames.
    """
    n = len(s)
    m = _MARGIN_PX
    luts = _exposure_luts(cond, gain)  # (N, 256, 3)
    noise_pos, noise_neg = _noise_pool(rng, cond.noise_std, (cam.height, cam.width))
    noise_idx = rng.integers(len(noise_pos), size=n)
    out = np.empty((n, cam.height, cam.width, 3), dtype=np.uint8)
    for i in range(n):
        depth_off = -lateral_m[i]  # camera further from the facades -> larger depths
        img = _planar(layers.background, SKYLINE_DEPTH_M + depth_off, s[i], cam)
        _over(img, _planar(layers.facade, FACADE_DEPTH_M + depth_off, s[i], cam))
        g0, ground = _ground(layers.ground, FACADE_DEPTH_M + depth_off, lateral_m[i], s[i], cam)
        img[g0:] = ground
        near = _planar(layers.furniture, FURNITURE_DEPTH_M + depth_off, s[i], cam)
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


def _exposure_luts(cond: Condition, gain: np.ndarray) -> np.ndarray:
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


def _planar(tex: Texture, depth_m: float, s_cam: float, cam: Camera) -> np.ndarray | None:
    """Render a vertical planar layer at ``depth_m`` as (Hr, Wr, C) uint8 (alpha 0 outside).

    Returns None for a layer with alpha whose view holds nothing opaque.
    """
    scale = depth_m / cam.f * tex.ppm  # texture pixels per render pixel
    col0 = (s_cam - tex.s0) * tex.ppm - cam.cx * scale  # texture column of render column 0
    row0 = (tex.top_m - CAMERA_HEIGHT_M) * tex.ppm - cam.hy * scale
    hr, wr = cam.render_shape
    c0 = min(max(int(np.floor(col0)) - 1, 0), tex.image.shape[1] - 1)
    c1 = min(max(int(np.ceil(col0 + wr * scale)) + 2, c0 + 1), tex.image.shape[1])
    if tex.image.shape[2] == 4 and tex.any_alpha[c1] == tex.any_alpha[c0]:
        return None
    inv = np.array([[scale, 0.0, col0 - c0], [0.0, scale, row0]])  # render pixel -> texture pixel
    border = cv2.BORDER_CONSTANT if tex.image.shape[2] == 4 else cv2.BORDER_REPLICATE
    return cv2.warpAffine(tex.image[:, c0:c1], inv, (wr, hr),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=border, borderValue=0)


def _ground(tex: Texture, facade_depth_m: float, lateral_m: float, s_cam: float, cam: Camera):
    """Render the ground plane in front of the facades: (first row, (rows, Wr, 3) uint8)."""
    below = cam.rows > 0.5
    z = np.full_like(cam.rows, np.inf)
    z[below] = cam.f * CAMERA_HEIGHT_M / cam.rows[below]  # depth of the ground seen by each row
    g0 = int(np.argmax(z < facade_depth_m))
    z = z[g0:]  # (Hg,)
    ell = lateral_m + z  # lateral coordinate of the ground point
    trow = (ell - GROUND_NEAR_M) * tex.ppm  # texture row 0 = nearest
    tcol = (s_cam + cam.cols[None, :] * (z[:, None] / cam.f) - tex.s0) * tex.ppm  # (Hg, Wr)
    c0 = max(int(np.floor(tcol.min())) - 1, 0)
    c1 = min(int(np.ceil(tcol.max())) + 2, tex.image.shape[1])
    map_x = (tcol - c0).astype(np.float32)
    map_y = np.ascontiguousarray(np.broadcast_to(trow.astype(np.float32)[:, None], map_x.shape))
    img = cv2.remap(tex.image[:, c0:c1], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return g0, img
