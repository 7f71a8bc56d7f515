"""Geographic positions to local metres, and positions CSV files."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

EARTH_RADIUS_M = 6_371_008.8  # mean Earth radius (IUGG)


def latlon_to_local_metres(lat_deg: np.ndarray, lon_deg: np.ndarray,
                           origin: tuple[float, float] | None = None) -> np.ndarray:
    """Degrees to planar metres (local equirectangular projection).

    Accurate to well under 0.1 % over the tens of kilometres of a driving route,
    which is far below GPS noise and a 40 m ground-truth tolerance. Both traverses
    of a pair must share one ``origin`` so their metres are comparable.

    Args:
        lat_deg: (N,) latitudes. lon_deg: (N,) longitudes.
        origin: (lat, lon) of the projection centre; the mean of the input if None.

    Returns:
        (N, 2) float64 (east, north) metres.
    """
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
    if origin is None:
        lat0, lon0 = float(lat.mean()), float(lon.mean())
    else:
        lat0, lon0 = np.radians(origin[0]), np.radians(origin[1])
    east = (lon - lon0) * np.cos(lat0) * EARTH_RADIUS_M
    north = (lat - lat0) * EARTH_RADIUS_M
    return np.stack([east, north], axis=1)


def read_positions_csv(path: str | Path) -> tuple[np.ndarray, str]:
    """Read a per-frame positions CSV with header ``x,y`` (metres) or ``lat,lon`` (degrees).

    Args:
        path: CSV file, one row per frame in sorted image order.

    Returns:
        ((N, 2) float64 values in file order, kind) with kind ``"xy"`` or ``"latlon"``.
        ``latlon`` values are (lat, lon) degrees, still to be projected with a shared origin.

    Raises:
        ValueError: missing columns, unparsable or NaN values (the row is named).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"positions CSV not found: {path}")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = [c.strip().lower() for c in (reader.fieldnames or [])]
        if {"x", "y"} <= set(fields):
            kind, cols = "xy", ("x", "y")
        elif {"lat", "lon"} <= set(fields):
            kind, cols = "latlon", ("lat", "lon")
        else:
            raise ValueError(
                f"{path}: expected a header with columns x,y (metres) or lat,lon (degrees), "
                f"got {reader.fieldnames}"
            )
        rows = []
        for line_no, row in enumerate(reader, start=2):
            row = {k.strip().lower(): v for k, v in row.items() if k is not None}
            try:
                vals = [float(row[c]) for c in cols]
            except (TypeError, ValueError) as exc:
                raise ValueError(
                    f"{path}: line {line_no}: could not parse {cols} from {row}"
                ) from exc
            if not all(np.isfinite(vals)):
                raise ValueError(f"{path}: line {line_no}: NaN or inf in {cols}: {vals}")
            rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no position rows")
    return np.asarray(rows, dtype=np.float64), kind
