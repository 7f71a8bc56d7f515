"""Writers of route pairs to the on-disk layouts the dataset loaders read.

:func:`save_as_folders` writes the ``dataset=folders`` layout read by
:func:`mspr_torch.data.loaders.load_folders`, e.g. to turn the demo route into image
files for another tool, or to fine-tune on a route given as folders. Every file goes
through :func:`mspr_torch.files.atomic_write_bytes`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2

from mspr_torch.data.route import RoutePair
from mspr_torch.files import atomic_write_bytes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FolderExport:
    """Where :func:`save_as_folders` wrote a pair.

    Attributes:
        reference_dir: folder of reference images ``000000.png``, ...
        query_dir: folder of query images.
        reference_positions: CSV with header ``x,y`` (metres), one row per reference image.
        query_positions: CSV with header ``x,y`` (metres), one row per query image.
    """

    reference_dir: Path
    query_dir: Path
    reference_positions: Path
    query_positions: Path


def save_as_folders(pair: RoutePair, out_dir: str | Path) -> FolderExport:
    """Write a pair as two image folders and two positions CSVs (the ``dataset=folders`` layout).

    ``out_dir/reference/000000.png ...``, ``out_dir/query/...``, and
    ``out_dir/reference.csv``, ``out_dir/query.csv`` with header ``x,y`` (metres), one row
    per image in sorted order. Each file is written atomically.

    Args:
        pair: a pair whose routes have positions (frames may be arrays or files).
        out_dir: destination folder (created).

    Returns:
        The paths written.
    """
    out_dir = Path(out_dir)
    paths = FolderExport(
        reference_dir=out_dir / "reference",
        query_dir=out_dir / "query",
        reference_positions=out_dir / "reference.csv",
        query_positions=out_dir / "query.csv",
    )
    for route, folder, csv_path in (
        (pair.reference, paths.reference_dir, paths.reference_positions),
        (pair.query, paths.query_dir, paths.query_positions),
    ):
        if route.positions_m is None:
            raise ValueError(f"route {route.name!r} has no positions_m; save_as_folders needs them")
        folder.mkdir(parents=True, exist_ok=True)
        digits = max(6, len(str(len(route) - 1)))
        for i, img in enumerate(route.iter_images()):
            ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            if not ok:
                raise ValueError(f"could not encode frame {i} of route {route.name!r} as PNG")
            atomic_write_bytes(folder / f"{i:0{digits}d}.png", buf.tobytes())
        lines = ["x,y"] + [f"{x:.4f},{y:.4f}" for x, y in route.positions_m]
        atomic_write_bytes(csv_path, ("\n".join(lines) + "\n").encode())
    log.info("wrote %s (%d + %d frames)", out_dir, len(pair.reference), len(pair.query))
    return paths
