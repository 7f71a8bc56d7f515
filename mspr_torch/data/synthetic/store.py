"""Rendered demo routes kept on disk, so that a run does not render the same street again.

Rendering is deterministic but not free: a 3,576-frame route pair takes about 10 s on
two cores, a large part of a whole run whose features are already cached. An entry is
keyed by every argument of the generator, the source of the renderer (every module of
this package and the ground truth's) and the versions of NumPy and OpenCV, which draw
and rasterise the street: change any of them and the route is rendered afresh, never
read stale. An entry is one uncompressed ``.npz`` (frames do not compress well), written
atomically; one that cannot be read is rendered again and replaced, with a warning.
"""

from __future__ import annotations

import hashlib
import json
import logging
import zipfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from mspr_torch.data import ground_truth
from mspr_torch.data.route import Route, RoutePair
from mspr_torch.files import atomic_open

log = logging.getLogger(__name__)

#: Version of the entry layout; another one is a cache miss.
STORE_FORMAT = 1
_ROUTE_FIELDS = ("frames", "positions_m", "timestamps_s", "odometry_m")


def _renderer_digest() -> str:
    """sha256 of the renderer's source files, in name order."""
    h = hashlib.sha256()
    files = sorted(Path(__file__).parent.glob("*.py")) + [Path(ground_truth.__file__)]
    for path in files:
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def route_key(arguments: dict[str, Any]) -> str:
    """The entry key (sha256 hex) of a generator call's arguments (JSON-serialisable values)."""
    text = json.dumps({
        "format": STORE_FORMAT,
        "arguments": arguments,
        "renderer": _renderer_digest(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
    }, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def entry_path(cache_dir: str | Path, name: str, key: str) -> Path:
    """``<cache_dir>/<name>-route-<key[:16]>.npz``."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
    return Path(cache_dir) / f"{safe}-route-{key[:16]}.npz"


def save_pair(path: Path, pair: RoutePair, key: str) -> None:
    """Write ``pair`` (array frames) to ``path`` atomically."""
    routes = [("reference", pair.reference), ("query", pair.query)]
    routes += [(f"training{i}", r) for i, r in enumerate(pair.training)]
    arrays: dict[str, np.ndarray] = {"ground_truth": pair.ground_truth.numpy()}
    for prefix, route in routes:
        for field in _ROUTE_FIELDS:
            value = getattr(route, field)
            if value is not None:
                arrays[f"{prefix}.{field}"] = np.asarray(value)
    meta = {
        "key": key,
        "name": pair.name,
        "tolerance": pair.tolerance,
        "routes": [[prefix, route.name] for prefix, route in routes],
    }
    arrays["meta"] = np.array(json.dumps(meta))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)


def load_pair(path: Path, key: str) -> RoutePair | None:
    """The pair stored at ``path`` under ``key``; None when there is none, or it is unreadable
    or another key's (logged as a warning)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("key") != key:
                raise ValueError(f"it holds key {str(meta.get('key'))[:16]}..., not {key[:16]}...")
            routes = {}
            for prefix, name in meta["routes"]:
                fields = {f: data[f"{prefix}.{f}"] if f"{prefix}.{f}" in data else None for f in _ROUTE_FIELDS}
                routes[prefix] = Route(name=name, **fields)
            gt = torch.from_numpy(data["ground_truth"])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        log.warning("rendered route %s cannot be read (%s); rendering it again", path, err)
        return None
    training = tuple(routes[p] for p, _ in meta["routes"] if p.startswith("training"))
    return RoutePair(meta["name"], routes["reference"], routes["query"], gt, meta["tolerance"], training=training)
