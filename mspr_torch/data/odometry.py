"""Travelled distance from odometry, read from a file or simulated with realistic drift.

Distance resampling (``pipeline.resample_step_m``) puts a query driven at another speed
back on the diagonal. When the distance comes from the same positions as the ground
truth, the evaluation is handed the alignment it is meant to find; a robot's wheel or
visual odometry drifts instead. :func:`read_odometry_csv` loads a user's odometry,
one row per frame; :func:`simulate_odometry` makes drifting odometry from positions
for tests and benchmarks (a scale error of a few per cent plus per-step noise).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

#: Column of an odometry CSV: distance travelled since the first frame, in metres.
ODOMETRY_COLUMN = "distance_m"


def read_odometry_csv(path: str | Path, n_frames: int) -> np.ndarray:
    """(N,) float64 distance travelled per frame from a CSV with header ``distance_m``.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: naming the file and row, when the header, the row count, a value
            (not a number, NaN) or the order (distance must not decrease) is wrong.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"odometry CSV not found: {path}")
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or ODOMETRY_COLUMN not in reader.fieldnames:
            raise ValueError(f"odometry CSV {path}: expected a header with column {ODOMETRY_COLUMN!r}, "
                             f"got {reader.fieldnames}")
        values = []
        for line, row in enumerate(reader, start=2):
            try:
                v = float(row[ODOMETRY_COLUMN])
            except (TypeError, ValueError):
                raise ValueError(f"odometry CSV {path} line {line}: {ODOMETRY_COLUMN}={row[ODOMETRY_COLUMN]!r} "
                                 f"is not a number") from None
            if not np.isfinite(v):
                raise ValueError(f"odometry CSV {path} line {line}: {ODOMETRY_COLUMN}={v} is not finite")
            values.append(v)
    if len(values) != n_frames:
        raise ValueError(f"odometry CSV {path} has {len(values)} rows but its traverse has {n_frames} frames; "
                         f"expected one row per frame")
    dist = np.asarray(values, dtype=np.float64)
    bad = np.nonzero(np.diff(dist) < 0)[0]
    if bad.size:
        raise ValueError(f"odometry CSV {path} line {bad[0] + 3}: distance decreases "
                         f"({dist[bad[0]]} -> {dist[bad[0] + 1]}); expected distance travelled")
    return dist


def simulate_odometry(
    positions_m: np.ndarray, *, scale_error: float = 0.03, noise: float = 0.02, seed: int = 0
) -> np.ndarray:
    """Drifting odometry along a traverse, from its positions.

    Args:
        positions_m: (N, 2) positions in metres.
        scale_error: relative scale error of the odometer (0.03: reads 3 % long).
        noise: relative per-step noise (standard deviation).
        seed: random seed.

    Returns:
        (N,) float64 distance travelled, starting at 0, never decreasing.
    """
    pos = np.asarray(positions_m, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2 or len(pos) < 1:
        raise ValueError(f"positions_m must be (N, 2) metres, got shape {pos.shape}")
    if not scale_error > -1:
        raise ValueError(f"scale_error must be > -1, got {scale_error}")
    rng = np.random.default_rng(seed)
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    steps = steps * (1.0 + scale_error) * (1.0 + noise * rng.standard_normal(len(steps)))
    return np.concatenate([[0.0], np.cumsum(np.abs(steps))])


def write_odometry_csv(path: str | Path, distance_m: np.ndarray) -> None:
    """Write ``distance_m`` as an odometry CSV (atomically) that :func:`read_odometry_csv` reads."""
    from mspr_torch.files import atomic_open

    with atomic_open(path) as f:
        w = csv.writer(f)
        w.writerow([ODOMETRY_COLUMN])
        w.writerows([[f"{v:.6f}"] for v in np.asarray(distance_m, dtype=np.float64)])
