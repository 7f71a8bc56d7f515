"""Scales and tilings: place-field labels for every reference frame.

Following Chen et al. (2016, §3.2), the reference traverse is cut into place
fields at several spatial scales. A scale of size ``D_k`` (frames, or metres along
the route) with ``N`` offsets gives ``N`` overlapping tilings; offset ``m``
(1-based, as in the paper) starts its tiling at

    O_m = D_k * (m - 1) / N                                   (Eq. 6)

so the tilings of one scale are shifted copies of each other, like the phases of
grid cells. Each tiling labels every reference frame with the index of its place
field; one Mahalanobis metric is later learned per tiling (see
:mod:`mspr_torch.heads`).

Positions: in frame units frame ``r`` sits at position ``r``; in metre units at
``distance_m[r] - distance_m[0]`` (distance travelled along the route, see
:meth:`mspr_torch.data.route.Route.distance_along_m`). Both use one rule: frame at
position ``x`` belongs to field ``floor((x - O_m) / D_k)``. Frames before ``O_m``
therefore form their own (shorter) leading field, and the frames after the last
full field form a shorter trailing field; neither is dropped. Field indices are
then renumbered ``0 .. n_fields - 1`` in route order (in metres a jump longer
than ``D_k`` can leave a field empty; empty fields get no index).

Keys: tiling ``m`` of a scale of size ``s`` is called ``f"s{s:g}_o{m}"``, e.g.
``"s24_o1"``; every head, checkpoint entry and metric uses that key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import torch

UNITS = ("frames", "metres")


@dataclass(frozen=True)
class Scale:
    """One spatial scale: place-field size and number of offset tilings.

    Attributes:
        size: place-field length, in frames (an integer) or metres, per the unit in use.
        offsets: number of tilings N, shifted by ``size * (m - 1) / N`` for m = 1..N.
    """

    size: float
    offsets: int

    def __post_init__(self) -> None:
        if not (isinstance(self.size, (int, float)) and math.isfinite(self.size) and self.size > 0):
            raise ValueError(f"Scale.size must be a positive finite number, got {self.size!r}")
        if isinstance(self.offsets, bool) or not isinstance(self.offsets, (int, np.integer)):
            raise ValueError(f"Scale.offsets must be an int >= 1, got {self.offsets!r}")
        if self.offsets < 1:
            raise ValueError(
                f"Scale(size={self.size:g}).offsets must be >= 1 (one tiling at least), "
                f"got {self.offsets}"
            )
        object.__setattr__(self, "offsets", int(self.offsets))

    def offset_value(self, m: int) -> float:
        """O_m = size * (m - 1) / offsets (Eq. 6), for 1-based offset index m."""
        if not 1 <= m <= self.offsets:
            raise ValueError(f"offset index m must be in 1..{self.offsets}, got {m}")
        return self.size * (m - 1) / self.offsets

    def key(self, m: int) -> str:
        """Name of tiling m (1-based) of this scale, e.g. ``"s24_o1"``."""
        if not 1 <= m <= self.offsets:
            raise ValueError(f"offset index m must be in 1..{self.offsets}, got {m}")
        return f"s{self.size:g}_o{m}"

    @property
    def keys(self) -> list[str]:
        """Keys of all tilings of this scale, in offset order."""
        return [self.key(m) for m in range(1, self.offsets + 1)]


@dataclass(frozen=True, eq=False)
class Tiling:
    """Place-field labels of the reference for one (scale, offset).

    Attributes:
        scale: the scale this tiling belongs to.
        m: 1-based offset index.
        offset: O_m in the scale's unit (frames or metres).
        labels: (R,) long, place-field index of every reference frame, 0..n_fields-1,
            non-decreasing along the route.
        n_fields: number of place fields.
        unit: ``"frames"`` or ``"metres"``.
    """

    scale: Scale
    m: int
    offset: float
    labels: torch.Tensor
    n_fields: int
    unit: str = "frames"

    @property
    def key(self) -> str:
        """``f"s{size:g}_o{m}"``."""
        return self.scale.key(self.m)


def check_scales(scales: Sequence[Scale], unit: str = "frames") -> list[Scale]:
    """Validate a scale list: non-empty, sizes strictly increasing, integer sizes in frames.

    Args:
        scales: the scales, smallest first.
        unit: ``"frames"`` or ``"metres"``.

    Returns:
        The scales as a list.
    """
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {UNITS}, got {unit!r}")
    scales = list(scales)
    if not scales:
        raise ValueError("scales must contain at least one Scale, got an empty list")
    for s in scales:
        if not isinstance(s, Scale):
            raise ValueError(f"scales must be Scale objects, got {type(s).__name__}: {s!r}")
        if unit == "frames" and float(s.size) != int(s.size):
            raise ValueError(
                f"scale size in frames must be an integer, got {s.size!r} "
                "(round it, or use unit='metres')"
            )
    sizes = [s.size for s in scales]
    for a, b in zip(sizes, sizes[1:]):
        if not b > a:
            raise ValueError(f"scale sizes must be strictly increasing, got {sizes}")
    return scales


def scales_from_records(
    records: Sequence[Mapping[str, Any] | Scale], unit: str = "frames"
) -> list[Scale]:
    """Scales from config records ``[{size: 6, offsets: 4}, {size: 12, offsets: 4}, ...]``.

    Args:
        records: mappings with exactly the keys ``size`` and ``offsets`` (or Scale objects).
        unit: ``"frames"`` (sizes must be integers) or ``"metres"``.

    Returns:
        The validated scales, in the given order (which must be strictly increasing).
    """
    out = []
    for i, rec in enumerate(records):
        if isinstance(rec, Scale):
            out.append(rec)
            continue
        keys = set(rec.keys())
        if keys != {"size", "offsets"}:
            raise ValueError(
                f"scale record {i} must have exactly the keys size and offsets, got {sorted(keys)}"
            )
        size = rec["size"]
        if unit == "frames" and isinstance(size, float) and size.is_integer():
            size = int(size)
        out.append(Scale(size=size, offsets=rec["offsets"]))
    return check_scales(out, unit)


def make_scales(
    smallest: float = 6,
    ratio: float = 2.0,
    count: int = 5,
    offsets: int = 4,
    unit: str = "frames",
) -> list[Scale]:
    """Geometric scale series of Chen et al. (2016, Table 1): ``smallest * ratio**k``.

    The paper uses smallest = 6 frames, ratios 2^(1/4) ... 2^(5/4) and up to 6
    scales; ratio 2 with count 6 gives 6, 12, 24, 48, 96, 192. In frame units each
    size is rounded half up to an integer (6 * 2^(1/4) = 7.14 -> 7, 6 * 2^(1/2) =
    8.49 -> 8); a ratio so small that two rounded sizes coincide is an error. In
    metres the sizes are kept exact.

    Args:
        smallest: size of the smallest scale (> 0).
        ratio: ratio between successive scales (> 1).
        count: number of scales (>= 1).
        offsets: number of offset tilings of every scale.
        unit: ``"frames"`` or ``"metres"``.

    Returns:
        ``count`` scales, smallest first.
    """
    if not ratio > 1:
        raise ValueError(f"ratio must be > 1, got {ratio}")
    if not (isinstance(count, (int, np.integer)) and count >= 1):
        raise ValueError(f"count must be an int >= 1, got {count!r}")
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {UNITS}, got {unit!r}")
    sizes = [smallest * ratio**k for k in range(count)]
    if unit == "frames":
        sizes = [int(math.floor(s + 0.5)) for s in sizes]
    return check_scales([Scale(size=s, offsets=offsets) for s in sizes], unit)


def build_tilings(
    scales: Sequence[Scale],
    n_frames: int | None = None,
    distance_m: np.ndarray | torch.Tensor | Sequence[float] | None = None,
) -> list[Tiling]:
    """All tilings of all scales, scale by scale, offsets in order.

    Give exactly one of ``n_frames`` (frame units: sizes are frame counts) or
    ``distance_m`` (metre units: sizes are metres along the route).

    Args:
        scales: strictly increasing scales.
        n_frames: R, number of reference frames.
        distance_m: (R,) non-decreasing distance travelled along the reference, metres.

    Returns:
        ``sum(s.offsets for s in scales)`` tilings, each with (R,) long labels on CPU.
    """
    if (n_frames is None) == (distance_m is None):
        raise ValueError("give exactly one of n_frames (frame units) or distance_m (metres)")
    if n_frames is not None:
        unit = "frames"
        if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
            raise ValueError(f"n_frames must be an int >= 1, got {n_frames!r}")
        pos = np.arange(int(n_frames), dtype=np.float64)
        # A scale of S frames covers frames [0, S): it fits when S <= R.
        route_len = float(n_frames)
        what = f"{n_frames} frames"
    else:
        unit = "metres"
        pos = np.asarray(
            distance_m.detach().cpu().numpy() if isinstance(distance_m, torch.Tensor) else distance_m,
            dtype=np.float64,
        )
        if pos.ndim != 1 or pos.size == 0:
            raise ValueError(f"distance_m must be (R,) with R >= 1, got shape {pos.shape}")
        if not np.isfinite(pos).all():
            raise ValueError("distance_m contains NaN or inf")
        if (np.diff(pos) < 0).any():
            bad = int(np.nonzero(np.diff(pos) < 0)[0][0]) + 1
            raise ValueError(f"distance_m must be non-decreasing, drops at frame {bad}")
        pos = pos - pos[0]
        route_len = float(pos[-1])
        what = f"{route_len:.6g} m"
    scales = check_scales(scales, unit)
    tilings: list[Tiling] = []
    for s in scales:
        if s.size > route_len:
            raise ValueError(
                f"scale {s.size:g} {unit} is longer than the reference route ({what})"
            )
        for m in range(1, s.offsets + 1):
            off = s.offset_value(m)
            # Small tolerance so that positions exactly on a boundary (r - O_m = j*D)
            # are not pushed down a field by float rounding.
            raw = np.floor((pos - off) / s.size + 1e-9).astype(np.int64)
            _, labels = np.unique(raw, return_inverse=True)
            labels = torch.from_numpy(labels.reshape(-1).astype(np.int64))
            tilings.append(
                Tiling(
                    scale=s,
                    m=m,
                    offset=float(off),
                    labels=labels,
                    n_fields=int(labels.max()) + 1,
                    unit=unit,
                )
            )
    return tilings
