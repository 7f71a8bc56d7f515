"""Condition augmentation: reference frames re-rendered under random appearance changes.

Metric heads are trained on the reference traverse alone but must match a query
traverse recorded under other conditions (night, another season, rain, fog). The
reference images alone carry no signal about such changes, so training sees each
reference frame under several random photometric and small geometric changes, and
features are extracted from every such *view* through the normal pipeline. This is
the common practice of photometric and geometric data augmentation (random crops and
colour changes as in Krizhevsky et al., NeurIPS 2012; brightness, contrast and
saturation jitter as in torchvision's ``ColorJitter``), with changes chosen to imitate
the conditions of place recognition: gamma, brightness, contrast, desaturation, haze
(fog, snow, glare), low light with sensor noise, blur and noise, after a random crop
and shift.

:class:`ConditionAugment` maps one (H, W, 3) uint8 RGB frame to another of the same
shape, deterministically per ``(seed, view, frame)``; :class:`AugmentedRoute` is one
view of a whole :class:`~mspr_torch.data.route.Route`, decoded lazily, with its own
name and fingerprint so that its features are cached apart from the original's.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, fields
from typing import Iterator

import cv2
import numpy as np

from mspr_torch.data.route import Route

#: Bumped whenever the same settings would produce other images (part of ``config()``,
#: hence of feature-cache keys).
AUGMENT_VERSION = 1

#: ITU-R BT.601 luma weights, as OpenCV and ``features.base.rgb_to_gray``.
_LUMA = np.array([0.2989, 0.5870, 0.1140], dtype=np.float32)

#: Noise std of the low-light change, before ``strength``.
_LOW_LIGHT_NOISE = (0.03, 0.08)
#: Level of the bright haze overlay, in [0, 1].
_HAZE_LEVEL = (0.8, 1.0)
#: Width in pixels at which ``blur_sigma`` is given.
_BLUR_REFERENCE_WIDTH = 64
#: Uniforms drawn per (view, frame): crop 3, shift 2, then a coin and a value per change,
#: plus the haze level and the low-light noise std.
_N_UNIFORMS = 5 + 2 * 8 + 2

#: Range fields: (identity value, condition on (low, high), text of that condition).
_RANGES = {
    "gamma": (1.0, lambda lo, hi: 0 < lo, "0 < low <= high"),
    "brightness": (0.0, lambda lo, hi: -1 <= lo and hi <= 1, "-1 <= low <= high <= 1"),
    "contrast": (1.0, lambda lo, hi: 0 <= lo, "0 <= low <= high"),
    "blur_sigma": (0.0, lambda lo, hi: 0 <= lo, "0 <= low <= high"),
    "noise_std": (0.0, lambda lo, hi: 0 <= lo, "0 <= low <= high"),
    "low_light": (1.0, lambda lo, hi: 0 < lo and hi <= 1, "0 < low <= high <= 1"),
    "desaturate": (0.0, lambda lo, hi: 0 <= lo and hi <= 1, "0 <= low <= high <= 1"),
    "haze": (0.0, lambda lo, hi: 0 <= lo and hi <= 1, "0 <= low <= high <= 1"),
    "crop": (1.0, lambda lo, hi: 0 < lo and hi <= 1, "0 < low <= high <= 1"),
}


@dataclass(frozen=True)
class ConditionParams:
    """The changes drawn for one (view, frame); a change not applied holds its identity value.

    Attributes:
        crop_scale: side of the crop as a fraction of the image side (1 = no crop).
        crop_x, crop_y: position of the crop within the free margin, in [0, 1].
        shift_x, shift_y: translation of the content, fraction of width / height.
        gamma: exponent (1 = none).
        brightness: added offset, fraction of full range (0 = none).
        contrast: factor about the image mean (1 = none).
        desaturate: blend fraction toward grey (0 = none).
        haze: blend fraction toward the overlay (0 = none).
        haze_level: grey level of the overlay, in [0, 1].
        low_light: intensity factor (1 = none).
        low_light_noise: std of the noise added with low light (0 = none).
        blur_sigma: Gaussian sigma in pixels at a 64-pixel-wide image (0 = none).
        noise_std: std of the additive sensor noise (0 = none).
        low_light_seed, noise_seed: seeds of the two noise fields.
    """

    crop_scale: float
    crop_x: float
    crop_y: float
    shift_x: float
    shift_y: float
    gamma: float
    brightness: float
    contrast: float
    desaturate: float
    haze: float
    haze_level: float
    low_light: float
    low_light_noise: float
    blur_sigma: float
    noise_std: float
    low_light_seed: int
    noise_seed: int


@dataclass(frozen=True)
class ConditionAugment:
    """Random condition changes of RGB frames, deterministic per (seed, view, frame).

    Every range is ``(low, high)``; a value is drawn uniformly in it (gamma
    log-uniformly). ``strength`` moves every range toward its identity value (gamma 1,
    brightness 0, contrast 1, blur 0, noise 0, low-light factor 1, desaturate 0, haze 0,
    shift 0, crop 1), so ``strength=0`` returns the input unchanged. The crop and the
    shift are always applied; each photometric change is applied with ``probability``
    (low light with ``probability / 2``), independently per (view, frame).

    Order: crop + shift (one affine warp, border replicated), then gamma, brightness,
    contrast, desaturate, haze, low light, blur, noise, in float32 [0, 1].

    Attributes:
        views: augmented views per frame (>= 1).
        seed: base seed (>= 0).
        strength: in [0, 1]; 0 = identity, 1 = the full ranges.
        probability: in [0, 1]; chance that each photometric change is applied.
        gamma: ``out = in ** gamma``.
        brightness: added offset, fraction of full range.
        contrast: factor about the image's mean luma.
        blur_sigma: Gaussian sigma in pixels at a 64-pixel-wide image (scaled with width).
        noise_std: additive Gaussian sensor noise, fraction of full range.
        low_light: night: multiply by this factor, then add noise of std 0.03-0.08
            (scaled by ``strength``); ``(1, 1)`` turns it off, noise included.
        desaturate: blend fraction toward grey (luma).
        haze: blend fraction toward a uniform bright overlay of level 0.8-1.0.
        shift: max translation, fraction of width / height, in [0, 0.5).
        crop: crop side fraction; the crop is resized back to the input size.
    """

    views: int = 2
    seed: int = 0
    strength: float = 1.0
    probability: float = 0.5
    gamma: tuple[float, float] = (0.5, 2.0)
    brightness: tuple[float, float] = (-0.25, 0.25)
    contrast: tuple[float, float] = (0.5, 1.5)
    blur_sigma: tuple[float, float] = (0.0, 1.5)
    noise_std: tuple[float, float] = (0.0, 0.06)
    low_light: tuple[float, float] = (0.15, 0.5)
    desaturate: tuple[float, float] = (0.0, 1.0)
    haze: tuple[float, float] = (0.0, 0.5)
    shift: float = 0.05
    crop: tuple[float, float] = (0.85, 1.0)

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: normalise in place once
        set_(self, "views", _integer("ConditionAugment.views", self.views, 1))
        set_(self, "seed", _integer("ConditionAugment.seed", self.seed, 0))
        for name in ("strength", "probability"):
            set_(self, name, _unit_float(name, getattr(self, name)))
        for name, (_, ok, text) in _RANGES.items():
            set_(self, name, _range(name, getattr(self, name), ok, text))
        shift = _float("shift", self.shift, "0 <= shift < 0.5")
        if not 0 <= shift < 0.5:
            raise ValueError(
                f"ConditionAugment.shift must satisfy 0 <= shift < 0.5, got {self.shift!r}"
            )
        set_(self, "shift", shift)

    def config(self) -> dict:
        """JSON-able description of every field and the algorithm version (for cache keys)."""
        out = {"version": AUGMENT_VERSION}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    def draw(self, view: int, frame: int) -> ConditionParams:
        """The changes for one (view, frame), from ``default_rng([seed, view, frame])``.

        Every random number is drawn on every call, in one fixed order, whichever changes
        are applied, so that changing one setting does not reshuffle the others.
        """
        self._check_view(view)
        frame = _integer("frame", frame, 0)
        rng = np.random.default_rng([self.seed, view, frame])
        u = iter(rng.random(_N_UNIFORMS).tolist())  # consumed in the order below
        seeds = rng.integers(0, 2**32, size=2).tolist()
        s, p = self.strength, self.probability

        def pick(name: str) -> float:
            lo, hi = self._scaled(name)
            if name == "gamma":  # log-uniform: 0.5 and 2 are equally likely
                return math.exp(_lerp((math.log(lo), math.log(hi)), next(u)))
            return _lerp((lo, hi), next(u))

        def change(name: str, chance: float = p) -> tuple[float, bool]:
            # Coin, then value, both drawn whether applied or not.
            on = next(u) < chance
            value = pick(name)
            return (value if on else _RANGES[name][0]), on

        crop_scale, crop_x, crop_y = pick("crop"), next(u), next(u)
        shift_x = self.shift * s * (2 * next(u) - 1)
        shift_y = self.shift * s * (2 * next(u) - 1)
        gamma, _ = change("gamma")
        brightness, _ = change("brightness")
        contrast, _ = change("contrast")
        desaturate, _ = change("desaturate")
        haze, _ = change("haze")
        haze_level = _lerp(_HAZE_LEVEL, next(u))
        low_light, dark = change("low_light", p / 2)
        low_light_noise = s * _lerp(_LOW_LIGHT_NOISE, next(u))
        # A low-light range of (1, 1) turns the change off, its noise included.
        low_light_noise = low_light_noise if dark and low_light != 1 else 0.0
        blur_sigma, _ = change("blur_sigma")
        noise_std, _ = change("noise_std")
        assert next(u, None) is None, "_N_UNIFORMS and the draws above disagree"
        return ConditionParams(
            crop_scale=crop_scale,
            crop_x=crop_x,
            crop_y=crop_y,
            shift_x=shift_x,
            shift_y=shift_y,
            gamma=gamma,
            brightness=brightness,
            contrast=contrast,
            desaturate=desaturate,
            haze=haze,
            haze_level=haze_level,
            low_light=low_light,
            low_light_noise=low_light_noise,
            blur_sigma=blur_sigma,
            noise_std=noise_std,
            low_light_seed=seeds[0],
            noise_seed=seeds[1],
        )

    def __call__(self, image: np.ndarray, view: int, frame: int) -> np.ndarray:
        """Augment one frame.

        Args:
            image: (H, W, 3) uint8 RGB.
            view: which view, 0..views-1.
            frame: frame index (>= 0), part of the seed.

        Returns:
            (H, W, 3) uint8 RGB, same shape; the same for the same (seed, view, frame).
        """
        params = self.draw(view, frame)  # validates view and frame first
        return apply_condition(image, params)

    def _scaled(self, name: str) -> tuple[float, float]:
        """Range ``name`` moved toward its identity value by ``strength``."""
        identity = _RANGES[name][0]
        lo, hi = getattr(self, name)
        if name == "gamma":  # in log space, where 0.5 and 2 are equally far from 1
            return lo**self.strength, hi**self.strength
        s = self.strength
        return identity + s * (lo - identity), identity + s * (hi - identity)

    def _check_view(self, view: int) -> None:
        is_int = isinstance(view, (int, np.integer)) and not isinstance(view, bool)
        if not is_int or not 0 <= view < self.views:
            raise ValueError(
                f"view must be an int in 0..{self.views - 1} (views={self.views}), got {view!r}"
            )


def apply_condition(image: np.ndarray, params: ConditionParams) -> np.ndarray:
    """Apply drawn changes to one frame: (H, W, 3) uint8 RGB -> (H, W, 3) uint8 RGB.

    Changes at their identity value are skipped, so identity params return the input.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    h, w = image.shape[:2]
    p = params
    x = image.astype(np.float32) / 255  # [H,W,3] in [0, 1]

    if p.crop_scale != 1 or p.shift_x != 0 or p.shift_y != 0:
        x = _crop_shift(x, p)
    if p.gamma != 1:
        x = np.power(x, np.float32(p.gamma))
    if p.brightness != 0:
        x = np.clip(x + np.float32(p.brightness), 0, 1)
    if p.contrast != 1:
        mean = np.float32((x @ _LUMA).mean())
        x = np.clip(mean + np.float32(p.contrast) * (x - mean), 0, 1)
    if p.desaturate != 0:
        grey = (x @ _LUMA)[..., None]  # [H,W,1]
        x = x + np.float32(p.desaturate) * (grey - x)
    if p.haze != 0:
        x = x + np.float32(p.haze) * (np.float32(p.haze_level) - x)
    if p.low_light != 1 or p.low_light_noise != 0:
        noise = np.random.default_rng(p.low_light_seed).standard_normal(x.shape, dtype=np.float32)
        x = np.clip(x * np.float32(p.low_light) + np.float32(p.low_light_noise) * noise, 0, 1)
    if p.blur_sigma != 0:
        sigma = p.blur_sigma * w / _BLUR_REFERENCE_WIDTH  # same blur relative to image size
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=sigma, sigmaY=sigma)
    if p.noise_std != 0:
        noise = np.random.default_rng(p.noise_seed).standard_normal(x.shape, dtype=np.float32)
        x = x + np.float32(p.noise_std) * noise
    return np.clip(np.rint(x * 255), 0, 255).astype(np.uint8).reshape(h, w, 3)


def _crop_shift(x: np.ndarray, p: ConditionParams) -> np.ndarray:
    """Crop a (scale * H, scale * W) window, resize it to (H, W) and translate, in one warp."""
    h, w = x.shape[:2]
    s = p.crop_scale
    x0, y0 = p.crop_x * (1 - s) * w, p.crop_y * (1 - s) * h  # crop corner in input pixels
    dx, dy = p.shift_x * w, p.shift_y * h
    # input -> output, pixel centres aligned: x_out + 0.5 = (x_in + 0.5 - x0) / s, then shift
    m = np.array(
        [[1 / s, 0, (0.5 - x0) / s - 0.5 + dx], [0, 1 / s, (0.5 - y0) / s - 0.5 + dy]],
        dtype=np.float64,
    )
    out = cv2.warpAffine(x, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(h, w, 3)  # OpenCV drops the channel axis of 1-pixel-wide results


class AugmentedRoute:
    """One augmented view of a Route, decoded lazily: what extract_features needs.

    Frame i is ``augment(route.image(i), view, i)``: (H, W, 3) uint8 RGB. The name
    (``"<route>~aug<view>"``) and the fingerprint differ per view and per augmentation
    config, so each view's features are cached apart.
    """

    def __init__(self, route: Route, augment: ConditionAugment, view: int) -> None:
        augment._check_view(view)
        self.route = route
        self.augment = augment
        self.view = int(view)

    def __repr__(self) -> str:
        return f"AugmentedRoute({self.name!r}, n={len(self)})"

    @property
    def name(self) -> str:
        return f"{self.route.name}~aug{self.view}"

    def __len__(self) -> int:
        return len(self.route)

    @property
    def positions_m(self) -> np.ndarray | None:
        return self.route.positions_m

    @property
    def timestamps_s(self) -> np.ndarray | None:
        return self.route.timestamps_s

    @property
    def odometry_m(self) -> np.ndarray | None:
        return self.route.odometry_m

    @property
    def is_files(self) -> bool:
        return self.route.is_files

    def distance_along_m(self) -> np.ndarray | None:
        """(N,) distance travelled in metres, as the original route's."""
        return self.route.distance_along_m()

    def image(self, i: int) -> np.ndarray:
        """Frame i, augmented: (H, W, 3) uint8 RGB."""
        return self.augment(self.route.image(i), self.view, i)

    def iter_images(self) -> Iterator[np.ndarray]:
        """All frames in order, each (H, W, 3) uint8 RGB."""
        for i in range(len(self)):
            yield self.image(i)

    def fingerprint(self) -> str:
        """sha256 hex of the route's fingerprint, the augmentation config and the view."""
        h = hashlib.sha256()
        h.update(self.route.fingerprint().encode())
        h.update(b"\n" + json.dumps(self.augment.config(), sort_keys=True).encode())
        h.update(f"\nview={self.view}".encode())
        return h.hexdigest()


def augmented_views(route: Route, augment: ConditionAugment) -> list[AugmentedRoute]:
    """All ``augment.views`` views of a route."""
    return [AugmentedRoute(route, augment, v) for v in range(augment.views)]


def _lerp(bounds: tuple[float, float], u: float) -> float:
    return bounds[0] + u * (bounds[1] - bounds[0])


def _integer(label: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{label} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _float(name: str, value, expected: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        out = math.nan
    if not math.isfinite(out):
        raise ValueError(
            f"ConditionAugment.{name} must be a finite number with {expected}, got {value!r}"
        )
    return out


def _unit_float(name: str, value) -> float:
    out = _float(name, value, "0 <= value <= 1")
    if not 0 <= out <= 1:
        raise ValueError(f"ConditionAugment.{name} must be in [0, 1], got {value!r}")
    return out


def _range(name: str, value, ok, text: str) -> tuple[float, float]:
    """``value`` as a (low, high) tuple of floats (lists and Hydra ListConfigs accepted)."""
    pair = None
    if not isinstance(value, (str, bytes)):
        try:
            pair = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            pair = None
    if pair is None or len(pair) != 2 or not all(math.isfinite(v) for v in pair):
        raise ValueError(f"ConditionAugment.{name} must be (low, high) with {text}, got {value!r}")
    lo, hi = pair
    if not (lo <= hi and ok(lo, hi)):
        raise ValueError(f"ConditionAugment.{name} must be (low, high) with {text}, got {pair}")
    return pair
