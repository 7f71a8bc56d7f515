"""Light conditions of the demo route's traverses: day for the reference, dusk for the query.

A condition sets both what the scene looks like (sky colours, clouds, lit windows) and
how the sensor records it (exposure gain and its slow drift, gamma, contrast, colour
cast, blur, noise). Dusk is a blend of the day towards darker, warmer, lower-contrast
light with a different sky and some windows lit; its strength ``a`` in [0, 1] is the
route's ``appearance_change`` (0 keeps the day's scene with a noisier sensor).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Condition:
    """Appearance of one traverse.

    Attributes:
        gain: exposure gain (1 = day).
        gamma: exponent applied to the exposed value in [0, 1].
        contrast: contrast around mid-grey 0.45.
        cast: per-channel (R, G, B) multipliers, the colour of the light.
        noise_std: standard deviation of the sensor noise, in 0..255 grey levels.
        blur_sigma: Gaussian blur of the optics, pixels (0 = none).
        lit_fraction: probability that a window or shop front is lit.
        sky_top: RGB 0..255 of the sky at the zenith.
        sky_horizon: RGB 0..255 of the sky at the horizon (also the haze colour).
        cloud_rgb: RGB 0..255 of the clouds.
        gain_drift: relative amplitude of slow gain changes along the route.
    """

    gain: float
    gamma: float
    contrast: float
    cast: tuple[float, float, float]
    noise_std: float
    blur_sigma: float
    lit_fraction: float
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    cloud_rgb: tuple[float, float, float]
    gain_drift: float


def day() -> Condition:
    """The reference's condition: good daylight, a blue sky, no window lit."""
    return Condition(
        gain=1.0, gamma=1.0, contrast=1.0, cast=(1.0, 1.0, 1.0), noise_std=2.0,
        blur_sigma=0.0, lit_fraction=0.0, sky_top=(70, 130, 215), sky_horizon=(190, 215, 240),
        cloud_rgb=(245, 245, 250), gain_drift=0.03,
    )


def dusk(a: float) -> Condition:
    """The query's condition: dusk with strength ``a``.

    Args:
        a: strength in [0, 1]; 0 is the day condition with a noisier sensor.

    Returns:
        The Condition.
    """

    def mix(day_value, dusk_value):
        return tuple(float(d + a * (k - d)) for d, k in zip(day_value, dusk_value))

    ref = day()
    return Condition(
        gain=1.0 - 0.42 * a,
        gamma=1.0 + 0.35 * a,
        contrast=1.0 - 0.25 * a,
        cast=mix((1, 1, 1), (1.12, 0.98, 0.8)),
        noise_std=2.0 + 5.0 * a,
        blur_sigma=0.7 * a,
        lit_fraction=0.35 * a,
        sky_top=mix(ref.sky_top, (150, 135, 175)),
        sky_horizon=mix(ref.sky_horizon, (250, 175, 125)),
        cloud_rgb=mix(ref.cloud_rgb, (205, 160, 165)),
        gain_drift=0.03 + 0.07 * a,
    )
