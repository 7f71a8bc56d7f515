"""The study grid: settings of ``count`` scales at a ratio ``2 ** (k / 4)`` between scales.

Chen, Jacobson, Milford et al. (2016, §5.2) vary the number of scales from 1 to 6 and
the ratio between successive scales from 2^(1/4) to 2^(5/4). Each setting's sizes come
from :func:`mspr_torch.scales.make_scales`, as ``conf/scales/paper.yaml`` builds them,
so a setting is exactly what a run with those overrides uses.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mspr_torch.scales import make_scales

#: Scaling ratios are 2 ** (k / RATIO_ROOT) for integer exponents k (the paper: k = 1..5).
RATIO_ROOT = 4


@dataclass(frozen=True)
class StudySetting:
    """One cell of the study grid: ``count`` scales, ratio ``2 ** (ratio_k / 4)``.

    Attributes:
        count: number of scales.
        ratio_k: exponent k of the ratio 2^(k/4).
        sizes: the scale sizes, smallest first (``make_scales``; rounded in frames).
    """

    count: int
    ratio_k: int
    sizes: tuple[float, ...]

    @property
    def ratio(self) -> float:
        """The ratio between successive scales, ``2 ** (ratio_k / 4)``."""
        return ratio_from_exponent(self.ratio_k)

    @property
    def label(self) -> str:
        """``"2^(k/4)"``."""
        return f"2^({self.ratio_k}/{RATIO_ROOT})"


def ratio_from_exponent(k: int) -> float:
    """``2 ** (k / 4)``, the ratio of exponent k."""
    return 2.0 ** (k / RATIO_ROOT)


def study_settings(
    counts: Sequence[int],
    ratio_ks: Sequence[int],
    *,
    smallest: float = 6,
    offsets: int = 4,
    unit: str = "frames",
) -> list[StudySetting]:
    """The grid counts x ratios, count-major, with the sizes ``make_scales`` gives.

    Args:
        counts: numbers of scales, each >= 1.
        ratio_ks: ratio exponents k (ratio 2^(k/4)), each >= 1.
        smallest: size of the smallest scale (conf/scales/paper.yaml: 6 frames).
        offsets: offset tilings per scale (only validated here).
        unit: ``"frames"`` or ``"metres"``.

    Returns:
        ``len(counts) * len(ratio_ks)`` settings. Every count-1 setting has the same sizes.
    """
    if not counts or not ratio_ks:
        raise ValueError(
            f"counts and ratio_ks must be non-empty, got {list(counts)} and {list(ratio_ks)}"
        )
    out = []
    for count in counts:
        for k in ratio_ks:
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
                raise ValueError(
                    f"ratio exponents must be ints >= 1 (ratio 2^(k/4) > 1), got {k!r}"
                )
            scales = make_scales(smallest, ratio_from_exponent(int(k)), int(count), offsets, unit)
            out.append(StudySetting(int(count), int(k), tuple(s.size for s in scales)))
    return out


def infeasible_reason(
    setting: StudySetting, route_length: float, unit: str = "frames"
) -> str | None:
    """Why a setting cannot run on a route of ``route_length``, or None when it can.

    Args:
        setting: the setting.
        route_length: length of the shorter traverse, in the unit of the sizes.
        unit: ``"frames"`` or ``"metres"``, for the message.

    Returns:
        ``"n/a (longest scale S > route length L frames)"`` or None.
    """
    longest = max(setting.sizes)
    if longest > route_length:
        return f"n/a (longest scale {longest:g} > route length {route_length:g} {unit})"
    return None
