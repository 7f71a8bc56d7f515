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

    Column names are matched without case or surrounding spaces; other columns are
    ignored; blank lines are skipped; a UTF-8 byte-order mark is accepted.

    Args:
        path: CSV file, one row per frame in sorted image order.

    Returns:
        ((N, 2) float64 values in file order, kind) with kind ``"xy"`` or ``"latlon"``.
        ``latlon`` values are (lat, lon) degrees, still to be projected with a shared origin.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: naming the file, when it is not UTF-8 text or not CSV, lacks the
            columns, or a cell is missing, not a number, NaN or inf (line and column named).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"positions CSV not found: {path}")
    try:
        # utf-8-sig: spreadsheet exports often start with a byte-order mark
        with path.open(newline="", encoding="utf-8-sig") as f:
            return _read_positions(csv.DictReader(f), path)
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path}: not a UTF-8 text file (byte {err.start}: {err.reason}); expected a CSV "
            f"with header x,y (metres) or lat,lon (degrees)"
        ) from None
    except csv.Error as err:  # e.g. NUL bytes: a binary file named .csv
        raise ValueError(f"{path}: not a readable CSV file ({err}); expected a CSV with header "
                         f"x,y (metres) or lat,lon (degrees)") from None


def _read_positions(reader: csv.DictReader, path: Path) -> tuple[np.ndarray, str]:
    """The rows of an open positions CSV (see :func:`read_positions_csv`)."""
    fields = [c.strip().lower() for c in (reader.fieldnames or [])]
    if {"x", "y"} <= set(fields):
        kind, cols, unit = "xy", ("x", "y"), "metres"
    elif {"lat", "lon"} <= set(fields):
        kind, cols, unit = "latlon", ("lat", "lon"), "degrees"
    else:
        raise ValueError(
            f"{path}: expected a header with columns x,y (metres) or lat,lon (degrees), "
            f"got {reader.fieldnames}"
        )
    rows = []
    for row in reader:
        line_no = reader.line_num  # the file's line, blank lines and quoted newlines included
        row = {k.strip().lower(): v for k, v in row.items() if k is not None}
        vals = []
        for c in cols:
            cell = row.get(c)
            if cell is None or not cell.strip():
                raise ValueError(f"{path}: line {line_no}, column {c!r}: missing value; "
                                 f"expected a number ({unit})")
            try:
                vals.append(float(cell))
            except ValueError:
                raise ValueError(f"{path}: line {line_no}, column {c!r}: {cell!r} is not a number; "
                                 f"expected {unit}") from None
        if not all(np.isfinite(vals)):
            raise ValueError(f"{path}: line {line_no}: NaN or inf in {cols}: {vals}")
        rows.append(vals)
    if not rows:
        raise ValueError(f"{path}: no position rows (expected one row per image after the header)")
    return np.asarray(rows, dtype=np.float64), kind
