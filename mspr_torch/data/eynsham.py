"""Eynsham (Cummins & Newman, FAB-MAP 2.0, IJRR 2011): two loops of the same ~35 km route.

Two layouts are read, both as distributed:

``zenodo`` (the original archive, ``Eynsham.zip``, Zenodo record 1243106)::

    <data_dir>/Images/*.ppm            grayscale Ladybug tiles, 5 per panorama, in capture
                                       order when sorted by name; the first 5 files precede
                                       the GPS track and are skipped
    <data_dir>/Route_map/Eynsham.kml   one LineString: "lon,lat,alt" per panorama (the last
                                       two entries have no panorama and are dropped)

  The panoramas are consecutive: the first 4787 are the first loop (the reference),
  the rest the second loop (the query). ``data_dir`` may also be the folder holding
  ``Eynsham/``. Each frame is the chosen camera tiles side by side.

``utm_folders`` (the layout of the common VPR dataset converters)::

    <data_dir>/images/test/{database|gallery}/@east@north@zone@letter@lat@lon@pano@tile@...@.jpg
    <data_dir>/images/test/queries/...

  positions come from the UTM fields of each file name.

Ground truth: reference frames within ``tolerance_m`` (40 m in the papers) of the
query frame's GPS position.
"""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from mspr_torch.data.geo import latlon_to_local_metres
from mspr_torch.data.ground_truth import metre_tolerance_mask
from mspr_torch.data.images import IMAGE_SUFFIXES, natural_key
from mspr_torch.data.loaders import check_data_dir
from mspr_torch.data.route import Route, RoutePair

#: Panoramas in the first loop of the distributed archive.
FIRST_LOOP_PANORAMAS = 4787
TILES_PER_PANORAMA = 5


def load_eynsham(
    *,
    data_dir: str | Path,
    layout: str = "auto",
    tiles: list[int] | tuple[int, ...] = (0, 1, 2, 3, 4),
    tiles_per_panorama: int = TILES_PER_PANORAMA,
    skip_leading_images: int = 5,
    drop_trailing_gps: int = 2,
    split_index: int = FIRST_LOOP_PANORAMAS,
    tolerance_m: float = 40.0,
    name: str = "eynsham",
) -> RoutePair:
    """Load Eynsham as a (first loop, second loop) pair with a metre ground truth.

    Args:
        data_dir: the dataset folder (see the module docstring for both layouts).
        layout: ``"zenodo"``, ``"utm_folders"`` or ``"auto"`` (detected from the files).
        tiles: camera tiles (0-based) stitched left to right into each frame.
        tiles_per_panorama: tiles per panorama in ``Images/`` (5 for the Ladybug2).
        skip_leading_images: files before the first GPS-tagged panorama (zenodo layout).
        drop_trailing_gps: KML coordinates after the last panorama (zenodo layout).
        split_index: panoramas in the first loop (zenodo layout).
        tolerance_m: ground-truth radius in metres.

    Returns:
        The pair: reference = first loop, query = second loop, with positions in metres.
    """
    root = check_data_dir(data_dir, name)
    if (root / "Eynsham").is_dir() and not (root / "Images").is_dir():
        root = root / "Eynsham"
    if layout == "auto":
        layout = "zenodo" if (root / "Images").is_dir() else "utm_folders"
    tiles = tuple(int(t) for t in tiles)
    if not tiles or any(not 0 <= t < tiles_per_panorama for t in tiles):
        raise ValueError(f"tiles must be a non-empty subset of 0..{tiles_per_panorama - 1}, got {tiles}")
    if layout == "zenodo":
        ref, qry = _load_zenodo(root, tiles, tiles_per_panorama, skip_leading_images,
                                drop_trailing_gps, split_index)
    elif layout == "utm_folders":
        ref, qry = _load_utm_folders(root, tiles)
    else:
        raise ValueError(f"layout must be 'zenodo', 'utm_folders' or 'auto', got {layout!r}")
    gt = metre_tolerance_mask(qry.positions_m, ref.positions_m, tolerance_m)
    return RoutePair(name, ref, qry, gt, {"metres": float(tolerance_m)})


def read_kml_coordinates(path: Path) -> np.ndarray:
    """(N, 2) (lat, lon) degrees from every ``<coordinates>`` block of a KML file."""
    if not path.is_file():
        raise FileNotFoundError(f"Eynsham GPS track not found: {path} (expected Route_map/Eynsham.kml)")
    text = path.read_text(errors="replace")
    blocks = re.findall(r"<coordinates>(.*?)</coordinates>", text, flags=re.S)
    if not blocks:
        raise ValueError(f"{path}: no <coordinates> element")
    lonlat = []
    for block in blocks:
        for tok in block.split():
            parts = tok.split(",")
            try:
                lonlat.append((float(parts[0]), float(parts[1])))
            except (IndexError, ValueError) as exc:
                raise ValueError(f"{path}: bad coordinate {tok!r}, expected lon,lat[,alt]") from exc
    arr = np.asarray(lonlat, dtype=np.float64)
    return arr[:, ::-1].copy()


def _load_zenodo(root, tiles, tiles_per_panorama, skip_leading, drop_trailing, split_index):
    image_dir = root / "Images"
    files = sorted(
        (p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=natural_key
    )[skip_leading:]
    latlon = read_kml_coordinates(root / "Route_map" / "Eynsham.kml")
    if drop_trailing:
        latlon = latlon[:-drop_trailing]
    n_pano = len(latlon)
    if len(files) < n_pano * tiles_per_panorama:
        raise ValueError(
            f"{image_dir}: {len(files)} images after skipping {skip_leading}, but the GPS track has "
            f"{n_pano} panoramas x {tiles_per_panorama} tiles = {n_pano * tiles_per_panorama}"
        )
    if not 0 < split_index < n_pano:
        raise ValueError(f"split_index {split_index} outside 1..{n_pano - 1} ({n_pano} panoramas)")
    frames = [tuple(files[i * tiles_per_panorama + t] for t in tiles) for i in range(n_pano)]
    frames = [f[0] if len(f) == 1 else f for f in frames]
    pos = latlon_to_local_metres(latlon[:, 0], latlon[:, 1])
    ref = Route("first_loop", frames[:split_index], positions_m=pos[:split_index])
    qry = Route("second_loop", frames[split_index:], positions_m=pos[split_index:])
    return ref, qry


def _load_utm_folders(root, tiles):
    test = root / "images" / "test"
    ref_dir = next((test / d for d in ("database", "gallery") if (test / d).is_dir()), None)
    if ref_dir is None or not (test / "queries").is_dir():
        raise FileNotFoundError(
            f"{root}: neither layout found: expected Images/ + Route_map/Eynsham.kml, or "
            f"images/test/database (or gallery) + images/test/queries"
        )
    traverses = [_read_utm_folder(ref_dir, "first_loop", tiles),
                 _read_utm_folder(test / "queries", "second_loop", tiles)]
    return traverses[0], traverses[1]


def _read_utm_folder(folder: Path, route_name: str, tiles) -> Route:
    panos: dict[str, dict[int, Path]] = defaultdict(dict)
    east_north: dict[str, tuple[float, float]] = {}
    for p in folder.iterdir():
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        fields = p.name.split("@")
        try:
            east, north = float(fields[1]), float(fields[2])
            pano, tile = fields[7], int(fields[8]) if fields[8] else 0
        except (IndexError, ValueError) as exc:
            raise ValueError(
                f"{p}: file name is not @east@north@zone@letter@lat@lon@pano@tile@...@"
            ) from exc
        panos[pano][tile] = p
        east_north[pano] = (east, north)
    if not panos:
        raise FileNotFoundError(f"{folder}: no images")
    order = sorted(panos, key=lambda s: (len(s), s))
    frames = []
    for pano in order:
        missing = [t for t in tiles if t not in panos[pano]]
        if missing:
            raise ValueError(f"{folder}: panorama {pano} lacks tiles {missing}")
        f = tuple(panos[pano][t] for t in tiles)
        frames.append(f[0] if len(f) == 1 else f)
    pos = np.asarray([east_north[p] for p in order], dtype=np.float64)
    return Route(route_name, frames, positions_m=pos)
