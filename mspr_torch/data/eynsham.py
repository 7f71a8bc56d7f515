"""Eynsham (Cummins & Newman, FAB-MAP 2.0, IJRR 2011): two loops of the same ~35 km route.

Get it from Zenodo record 1243106 (https://zenodo.org/record/1243106, ``Eynsham.zip``).
Two layouts are read, both as distributed:

``zenodo`` (the original archive, unzipped)::

    <data_dir>/Images/grab_<sec>.<frac>-<tile>.ppm   grayscale Ladybug tiles, 5 per panorama;
                                                     ``<sec>.<frac>`` is the panorama's capture
                                                     time, ``<tile>`` the camera 0..4
    <data_dir>/Route_map/Eynsham.kml                 one LineString: "lon,lat,alt" per panorama
                                                     (the last two entries have no panorama
                                                     and are dropped)

  Tiles are grouped into panoramas by the timestamp in their file names and the
  panoramas ordered by time; every panorama must hold exactly tiles 0..4. The first
  panorama precedes the GPS track and is skipped. The next ones are consecutive: the
  first 4787 are the first loop (the reference), the rest the second loop (the query).
  ``data_dir`` may also be the folder holding ``Eynsham/``. Each frame is the chosen
  camera tiles side by side.

``utm_folders`` (the layout of the common VPR dataset converters)::

    <data_dir>/images/test/{database|gallery}/@east@north@zone@letter@lat@lon@pano@tile@...@.jpg
    <data_dir>/images/test/queries/...

  positions come from the UTM fields of each file name.

Ground truth: reference frames within ``tolerance_m`` of the query frame's GPS position.
Two radii are in use: 40 m is the papers' (Cummins & Newman; Chen et al.), the default;
25 m is the VPR benchmark convention (the common dataset converters and benchmarks).
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections import defaultdict
from decimal import Decimal
from pathlib import Path

import numpy as np

from mspr_torch.data.geo import latlon_to_local_metres
from mspr_torch.data.ground_truth import metre_tolerance_mask
from mspr_torch.data.images import IMAGE_SUFFIXES
from mspr_torch.data.loaders import check_data_dir
from mspr_torch.data.route import Route, RoutePair

#: Panoramas in the first loop of the distributed archive.
FIRST_LOOP_PANORAMAS = 4787
TILES_PER_PANORAMA = 5
#: Tile file names of the zenodo layout: ``grab_<sec>[.<frac>]-<tile>``, e.g.
#: ``grab_1151598468.480262-0.ppm``; the timestamp is shared by a panorama's tiles.
TILE_NAME = re.compile(r"grab_(?P<stamp>\d+(?:\.\d+)?)-(?P<tile>\d+)")
ZENODO_SOURCE = (
    "download Eynsham.zip from Zenodo record 1243106 (https://zenodo.org/record/1243106) and "
    "unzip it so that data_dir holds Images/grab_<sec>.<frac>-<tile>.ppm and "
    "Route_map/Eynsham.kml (or holds Eynsham/ with them)"
)


def load_eynsham(
    *,
    data_dir: str | Path,
    layout: str = "auto",
    tiles: list[int] | tuple[int, ...] = (0, 1, 2, 3, 4),
    tiles_per_panorama: int = TILES_PER_PANORAMA,
    skip_leading_panoramas: int = 1,
    skip_leading_images: int | None = None,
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
        tiles_per_panorama: tiles per panorama in ``Images/`` (5 for the Ladybug2); every
            panorama must hold exactly tiles 0..tiles_per_panorama-1 (zenodo layout).
        skip_leading_panoramas: panoramas (in time order) before the first GPS-tagged one
            (zenodo layout); 1 in the archive, i.e. its first 5 files.
        skip_leading_images: the same count in files, as earlier versions took it; when
            given it must be a multiple of ``tiles_per_panorama`` and overrides
            ``skip_leading_panoramas``.
        drop_trailing_gps: KML coordinates after the last panorama (zenodo layout).
        split_index: panoramas in the first loop (zenodo layout).
        tolerance_m: ground-truth radius in metres: 40.0 (default) is the papers'
            (Cummins & Newman; Chen et al.), 25.0 the VPR benchmark convention.

    Returns:
        The pair: reference = first loop, query = second loop, with positions in metres
        (and, for the zenodo layout, capture times in seconds).
    """
    root = _dataset_root(data_dir, name)
    if layout == "auto":
        layout = "zenodo" if (root / "Images").is_dir() else "utm_folders"
    tiles = tuple(int(t) for t in tiles)
    if not tiles or any(not 0 <= t < tiles_per_panorama for t in tiles):
        raise ValueError(
            f"tiles must be a non-empty subset of 0..{tiles_per_panorama - 1}, got {tiles}"
        )
    if layout == "zenodo":
        skip = _leading_panoramas(skip_leading_panoramas, skip_leading_images, tiles_per_panorama)
        ref, qry = _load_zenodo(root, tiles, tiles_per_panorama, skip, drop_trailing_gps,
                                split_index)
    elif layout == "utm_folders":
        ref, qry = _load_utm_folders(root, tiles)
    else:
        raise ValueError(f"layout must be 'zenodo', 'utm_folders' or 'auto', got {layout!r}")
    gt = metre_tolerance_mask(qry.positions_m, ref.positions_m, tolerance_m)
    return RoutePair(name, ref, qry, gt, {"metres": float(tolerance_m)})


def _dataset_root(data_dir, name: str) -> Path:
    """The folder holding ``Images/`` (or ``images/``); a missing one says where to get it."""
    try:
        root = check_data_dir(data_dir, name)
    except (FileNotFoundError, ValueError) as exc:
        raise type(exc)(f"{exc}; {ZENODO_SOURCE}") from exc
    if (root / "Eynsham").is_dir() and not (root / "Images").is_dir():
        root = root / "Eynsham"
    return root


def _leading_panoramas(panoramas: int, images: int | None, tiles_per_panorama: int) -> int:
    """Leading panoramas to skip, from either count (``images`` in files wins when given)."""
    if images is None:
        count = int(panoramas)
    elif images % tiles_per_panorama:
        raise ValueError(
            f"skip_leading_images={images} is not a whole number of panoramas of "
            f"{tiles_per_panorama} tiles; pass skip_leading_panoramas instead"
        )
    else:
        count = images // tiles_per_panorama
    if count < 0:
        raise ValueError(f"skip_leading_panoramas must be >= 0, got {count}")
    return count


def read_kml_coordinates(path: Path) -> np.ndarray:
    """(N, 2) (lat, lon) degrees of the route: the ``<coordinates>`` of the KML's LineString.

    Other elements' coordinates (e.g. Point placemarks marking places) are ignored. The
    KML namespace, if any (``http://www.opengis.net/kml/2.2``, older Google ones), does
    not matter: elements are matched by local name.
    """
    if not path.is_file():
        raise FileNotFoundError(
            f"Eynsham GPS track not found: {path} (expected Route_map/Eynsham.kml); {ZENODO_SOURCE}"
        )
    try:
        tree = ET.parse(path)
    except ET.ParseError as exc:
        raise ValueError(f"{path}: not a readable KML file ({exc})") from exc
    lines = [el for el in tree.iter() if _local_name(el.tag) == "LineString"]
    if len(lines) != 1:
        raise ValueError(
            f"{path}: expected one <LineString> (the route), found {len(lines)}"
        )
    coords = [el for el in lines[0] if _local_name(el.tag) == "coordinates"]
    if not coords or not (coords[0].text or "").strip():
        raise ValueError(f"{path}: the <LineString> has no <coordinates>")
    return _parse_lonlat(coords[0].text, path)[:, ::-1].copy()


def _local_name(tag) -> str:
    """``{namespace}name`` -> ``name`` (comments and other nodes give ``""``)."""
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


def _parse_lonlat(text: str, path: Path) -> np.ndarray:
    """(N, 2) (lon, lat) degrees from whitespace-separated ``lon,lat[,alt]`` tuples."""
    lonlat = []
    for tok in text.split():
        parts = tok.split(",")
        try:
            lonlat.append((float(parts[0]), float(parts[1])))
        except (IndexError, ValueError) as exc:
            raise ValueError(f"{path}: bad coordinate {tok!r}, expected lon,lat[,alt]") from exc
    return np.asarray(lonlat, dtype=np.float64)


def group_panoramas(image_dir: Path, tiles_per_panorama: int) -> list[tuple[str, tuple[Path, ...]]]:
    """Tile files of ``image_dir`` grouped by panorama timestamp, in time order.

    Args:
        image_dir: folder of ``grab_<sec>[.<frac>]-<tile>.<ext>`` files (other image
            names raise; non-image files are ignored).
        tiles_per_panorama: T, the tiles each panorama must hold (0..T-1, once each).

    Returns:
        P (timestamp string, T tile paths ordered by tile) pairs, oldest first.

    Raises:
        ValueError: naming the timestamp and files of the first panoramas with a missing,
            extra or duplicated tile, since grouping by position would shift every later one.
    """
    panos: dict[str, dict[int, list[Path]]] = defaultdict(lambda: defaultdict(list))
    for p in sorted(image_dir.iterdir()):
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        m = TILE_NAME.fullmatch(p.stem)
        if m is None:
            raise ValueError(
                f"{p}: tile file name is not grab_<sec>.<frac>-<tile> "
                f"(e.g. grab_1151598468.480262-0.ppm)"
            )
        panos[m["stamp"]][int(m["tile"])].append(p)
    if not panos:
        raise FileNotFoundError(f"{image_dir}: no tile images; {ZENODO_SOURCE}")
    problems = (_tile_problem(stamp, panos[stamp], tiles_per_panorama) for stamp in panos)
    bad = [msg for msg in problems if msg]
    if bad:
        more = f"; and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise ValueError(
            f"{image_dir}: {len(bad)} incomplete panorama(s): " + "; ".join(bad[:3]) + more
        )
    # Numeric time order; where names have equal digit counts it is also plain name order.
    order = sorted(panos, key=Decimal)
    return [(s, tuple(panos[s][t][0] for t in range(tiles_per_panorama))) for s in order]


def _tile_problem(stamp: str, by_tile: dict[int, list[Path]], tiles_per_panorama: int) -> str:
    """What is wrong with one panorama's tiles, or ``""`` when it holds 0..T-1 once each."""
    expected = range(tiles_per_panorama)
    missing = [t for t in expected if t not in by_tile]
    extra = sorted(t for t in by_tile if t not in expected)
    doubled = sorted(t for t in expected if len(by_tile.get(t, ())) > 1)
    if not (missing or extra or doubled):
        return ""
    files = ", ".join(p.name for t in sorted(by_tile) for p in by_tile[t])
    found = []
    if missing:
        found.append(f"missing tile(s) {missing}")
    if extra:
        found.append(f"extra tile(s) {extra}")
    if doubled:
        found.append(f"more than one file for tile(s) {doubled}")
    return (f"panorama {stamp} has files [{files}]: {', '.join(found)}; "
            f"expected exactly tiles 0..{tiles_per_panorama - 1}")


def _load_zenodo(root, tiles, tiles_per_panorama, skip_leading, drop_trailing, split_index):
    """(first loop, second loop) Routes from ``Images/`` and ``Route_map/Eynsham.kml``.

    Panoramas after the GPS track's last entry are ignored, as in the archive's converters.
    """
    image_dir = root / "Images"
    panos = group_panoramas(image_dir, tiles_per_panorama)[skip_leading:]
    latlon = read_kml_coordinates(root / "Route_map" / "Eynsham.kml")
    if drop_trailing:
        latlon = latlon[:-drop_trailing]
    n_pano = len(latlon)
    if len(panos) < n_pano:
        raise ValueError(
            f"{image_dir}: {len(panos)} panoramas after skipping {skip_leading}, but the GPS track "
            f"has {n_pano} (after dropping its last {drop_trailing} entries)"
        )
    if not 0 < split_index < n_pano:
        raise ValueError(f"split_index {split_index} outside 1..{n_pano - 1} ({n_pano} panoramas)")
    panos = panos[:n_pano]
    # One tile is a plain path; several are a tuple, stitched left to right by Route.
    frames = [files[tiles[0]] if len(tiles) == 1 else tuple(files[t] for t in tiles)
              for _, files in panos]
    times = np.asarray([float(stamp) for stamp, _ in panos], dtype=np.float64)
    pos = latlon_to_local_metres(latlon[:, 0], latlon[:, 1])
    ref = Route("first_loop", frames[:split_index], positions_m=pos[:split_index],
                timestamps_s=times[:split_index])
    qry = Route("second_loop", frames[split_index:], positions_m=pos[split_index:],
                timestamps_s=times[split_index:])
    return ref, qry


def _load_utm_folders(root, tiles):
    test = root / "images" / "test"
    ref_dir = next((test / d for d in ("database", "gallery") if (test / d).is_dir()), None)
    if ref_dir is None or not (test / "queries").is_dir():
        raise FileNotFoundError(
            f"{root}: neither layout found: expected Images/ + Route_map/Eynsham.kml, or "
            f"images/test/database (or gallery) + images/test/queries; {ZENODO_SOURCE}"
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
