"""Routes (one traverse of a path) and route pairs (reference + query with ground truth).

A :class:`Route` is an ordered sequence of frames, either image files decoded
lazily or a precomputed array, with optional positions in metres, timestamps and
odometry. A :class:`RoutePair` holds a reference and a query traverse and the
ground truth as a dense boolean (Q, R) mask: ``gt[q, r]`` is True when reference
frame r counts as a correct match for query frame q. Every ground-truth form
(frame tolerance, metre tolerance, explicit file) produces that mask; see
:mod:`mspr_torch.data.ground_truth`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch

from mspr_torch.data.images import load_image


@dataclass(frozen=True)
class Route:
    """One traverse: N ordered frames plus optional metric information.

    Attributes:
        name: traverse name (e.g. ``"day_left"``).
        frames: N image paths (decoded lazily), or N tuples of paths (camera tiles decoded
            and concatenated left to right into one panorama, e.g. Eynsham's Ladybug tiles),
            or an (N, H, W, 3) uint8 RGB array.
        positions_m: (N, 2) float64 positions in metres, or None.
        timestamps_s: (N,) float64 seconds, or None.
        odometry_m: (N,) float64 distance travelled along the route, or None.
    """

    name: str
    frames: Sequence[Path] | np.ndarray
    positions_m: np.ndarray | None = None
    timestamps_s: np.ndarray | None = None
    odometry_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.frames)
        if n == 0:
            raise ValueError(f"route {self.name!r} has no frames")
        if isinstance(self.frames, np.ndarray):
            if self.frames.ndim != 4 or self.frames.shape[-1] != 3 or self.frames.dtype != np.uint8:
                raise ValueError(
                    f"route {self.name!r}: frames array must be (N, H, W, 3) uint8, "
                    f"got {self.frames.shape} {self.frames.dtype}"
                )
        else:
            object.__setattr__(self, "frames", tuple(_as_frame(p) for p in self.frames))
        if self.positions_m is not None:
            pos = np.asarray(self.positions_m, dtype=np.float64)
            if pos.shape != (n, 2):
                raise ValueError(
                    f"route {self.name!r}: positions_m must be ({n}, 2) metres, got {pos.shape}"
                )
            _check_finite(pos, f"route {self.name!r} positions_m")
            object.__setattr__(self, "positions_m", pos)
        for attr in ("timestamps_s", "odometry_m"):
            val = getattr(self, attr)
            if val is not None:
                arr = np.asarray(val, dtype=np.float64)
                if arr.shape != (n,):
                    raise ValueError(
                        f"route {self.name!r}: {attr} must have shape ({n},), got {arr.shape}"
                    )
                _check_finite(arr, f"route {self.name!r} {attr}")
                object.__setattr__(self, attr, arr)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def is_files(self) -> bool:
        """True when frames are image files (decoded lazily)."""
        return not isinstance(self.frames, np.ndarray)

    def image(self, i: int) -> np.ndarray:
        """Frame i as an (H, W, 3) uint8 RGB array."""
        if not self.is_files:
            return self.frames[i]
        frame = self.frames[i]
        if isinstance(frame, tuple):
            tiles = [load_image(p) for p in frame]
            if len({t.shape[0] for t in tiles}) != 1:
                raise ValueError(
                    f"route {self.name!r} frame {i}: tiles {[str(p) for p in frame]} have "
                    f"different heights {[t.shape[0] for t in tiles]}; expected equal heights"
                )
            return np.concatenate(tiles, axis=1)
        return load_image(frame)

    def iter_images(self) -> Iterator[np.ndarray]:
        """All frames in order, each (H, W, 3) uint8 RGB."""
        for i in range(len(self)):
            yield self.image(i)

    def distance_along_m(self) -> np.ndarray | None:
        """(N,) distance travelled in metres: odometry, else cumulative position steps, else None."""
        if self.odometry_m is not None:
            return self.odometry_m
        if self.positions_m is not None:
            steps = np.linalg.norm(np.diff(self.positions_m, axis=0), axis=1)
            return np.concatenate([[0.0], np.cumsum(steps)])
        return None

    def fingerprint(self) -> str:
        """Identity of the frame content, for feature caches (paths + size + mtime, or array hash)."""
        import hashlib

        h = hashlib.sha256()
        if self.is_files:
            for frame in self.frames:
                for p in frame if isinstance(frame, tuple) else (frame,):
                    st = p.stat()
                    h.update(f"{p.resolve()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
        else:
            h.update(str(self.frames.shape).encode())
            h.update(np.ascontiguousarray(self.frames).tobytes())
        return h.hexdigest()


@dataclass(frozen=True)
class RoutePair:
    """A reference and a query traverse with ground truth.

    Attributes:
        name: dataset name (e.g. ``"gardens_point"``).
        reference: the reference traverse (R frames).
        query: the query traverse (Q frames).
        ground_truth: (Q, R) bool tensor; True where reference frame r is a correct match for q.
        tolerance: how the ground truth was made, e.g. ``{"frames": 2}`` or ``{"metres": 40.0}``.
        training: other traverses of the reference's route (R frames each, frame i at
            the reference's place i), used only to train the heads under more than one
            condition (``dataset.train_traverses``). Never the query.
    """

    name: str
    reference: Route
    query: Route
    ground_truth: torch.Tensor
    tolerance: dict = field(default_factory=dict)
    training: tuple[Route, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "training", tuple(self.training))
        for route in self.training:
            if len(route) != len(self.reference):
                raise ValueError(
                    f"{self.name}: training traverse {route.name!r} has {len(route)} frames, the "
                    f"reference {self.reference.name!r} has {len(self.reference)}; training traverses "
                    f"must be aligned frame by frame with the reference"
                )
            if route is self.query or (route.is_files and self.query.is_files and route.frames == self.query.frames):
                raise ValueError(
                    f"{self.name}: training traverse {route.name!r} is the query traverse; the query "
                    f"must never be used for training"
                )
        expected = (len(self.query), len(self.reference))
        gt = self.ground_truth
        if not isinstance(gt, torch.Tensor) or gt.dtype != torch.bool or tuple(gt.shape) != expected:
            got = tuple(gt.shape) if hasattr(gt, "shape") else type(gt).__name__
            raise ValueError(
                f"{self.name}: ground_truth must be a bool tensor of shape (Q, R) = {expected}, got {got}"
            )

    @property
    def has_ground_truth(self) -> torch.Tensor:
        """(Q,) bool: query frames with at least one correct reference frame."""
        return self.ground_truth.any(dim=1)

    def describe(self) -> dict:
        """The ``dataset`` block of ``metrics.json``."""
        return {
            "name": self.name,
            "reference": self.reference.name,
            "query": self.query.name,
            "n_reference": len(self.reference),
            "n_query": len(self.query),
            "tolerance": dict(self.tolerance),
            "training": [r.name for r in self.training],
        }


def _as_frame(frame) -> Path | tuple[Path, ...]:
    if isinstance(frame, (tuple, list)):
        return tuple(Path(p) for p in frame)
    return Path(frame)


def _check_finite(arr: np.ndarray, what: str) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        rows = np.unique(np.nonzero(bad)[0])[:5].tolist()
        raise ValueError(f"{what} contains NaN or inf (first bad rows: {rows})")
