"""Dataset loaders: each returns a :class:`~mspr_torch.data.route.RoutePair`.

Selected by ``conf/dataset/<name>.yaml`` (``_target_`` names the function here).
Real datasets are read in place from ``data_dir``; nothing is copied.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from mspr_torch.data.geo import latlon_to_local_metres, read_positions_csv
from mspr_torch.data.odometry import read_odometry_csv
from mspr_torch.data.ground_truth import (
    frame_tolerance_mask,
    load_vpr_bench_mask,
    metre_tolerance_mask,
)
from mspr_torch.data.images import list_images
from mspr_torch.data.route import Route, RoutePair

log = logging.getLogger(__name__)

GARDENS_POINT_TRAVERSES = ("day_left", "day_right", "night_right")


def check_data_dir(data_dir: str | Path | None, dataset: str) -> Path:
    """Resolve ``data_dir`` and fail clearly when it is missing or empty."""
    if data_dir is None or str(data_dir).strip() in ("", "???"):
        raise ValueError(
            f"dataset {dataset!r} needs a data_dir: pass dataset.data_dir=/path/to/{dataset}"
        )
    path = Path(data_dir).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"dataset {dataset!r}: data_dir {path} does not exist")
    if not any(path.iterdir()):
        raise FileNotFoundError(f"dataset {dataset!r}: data_dir {path} is empty")
    return path


def load_gardens_point(
    *,
    data_dir: str | Path,
    reference: str = "day_left",
    query: str = "day_right",
    tolerance_frames: int = 2,
    name: str = "gardens_point",
    train_traverses: Sequence[str] = (),
) -> RoutePair:
    """GardensPoint Walking (Glover 2014): three frame-aligned 200-frame traverses.

    Args:
        data_dir: folder holding ``day_left/``, ``day_right/``, ``night_right/``
            (``ImageNNN.jpg``), e.g. ``.../GardensPointWalking``.
        reference: traverse name for the reference. query: traverse name for the query.
        tolerance_frames: ground-truth tolerance (±frames); 2 is the usual choice.
        train_traverses: more traverses to train the heads on beside the reference (all
            are frame-aligned), e.g. ``["day_right"]`` with the night query; never the query.

    Returns:
        The pair with a frame-tolerance ground truth.
    """
    root = check_data_dir(data_dir, name)
    routes = {}
    extra = [(f"train_traverses[{i}]", t) for i, t in enumerate(train_traverses)]
    for role, traverse in (("reference", reference), ("query", query), *extra):
        if traverse not in GARDENS_POINT_TRAVERSES:
            raise ValueError(
                f"unknown GardensPoint traverse {traverse!r} for dataset.{role}; "
                f"valid: {', '.join(GARDENS_POINT_TRAVERSES)}"
            )
        if role != "query" and traverse == query:
            raise ValueError(f"dataset.{role}={traverse!r} is the query traverse; pick another")
        routes[role] = Route(name=traverse, frames=list_images(root / traverse))
    gt = frame_tolerance_mask(len(routes["query"]), len(routes["reference"]), tolerance_frames)
    return RoutePair(name, routes["reference"], routes["query"], gt, {"frames": tolerance_frames},
                     training=tuple(routes[role] for role, _ in extra))


def load_corridor(
    *,
    data_dir: str | Path,
    ground_truth_file: str | None = "ground_truth_new.npy",
    tolerance_frames: int = 2,
    name: str = "corridor",
) -> RoutePair:
    """Corridor (Milford 2013, VPR-Bench copy): ``ref/`` and ``query/`` + ``ground_truth_new.npy``.

    Args:
        data_dir: folder with ``ref/``, ``query/`` and the ground-truth file.
        ground_truth_file: VPR-Bench ground truth inside data_dir; None to use the
            frame tolerance instead.
        tolerance_frames: used when ground_truth_file is None (and recorded).
    """
    root = check_data_dir(data_dir, name)
    ref = Route(name="ref", frames=list_images(root / "ref"))
    qry = Route(name="query", frames=list_images(root / "query"))
    if ground_truth_file:
        gt = load_vpr_bench_mask(root / ground_truth_file, len(qry), len(ref))
        tol = {"file": ground_truth_file, "frames": tolerance_frames}
    else:
        gt = frame_tolerance_mask(len(qry), len(ref), tolerance_frames)
        tol = {"frames": tolerance_frames}
    return RoutePair(name, ref, qry, gt, tol)


def load_folders(
    *,
    reference_dir: str | Path,
    query_dir: str | Path,
    pairing: str = "index",
    tolerance_frames: int | None = 2,
    reference_positions: str | Path | None = None,
    query_positions: str | Path | None = None,
    tolerance_m: float | None = None,
    ground_truth_file: str | Path | None = None,
    name: str = "folders",
    train_traverses: Sequence[str | Path] = (),
    reference_odometry: str | Path | None = None,
    query_odometry: str | Path | None = None,
) -> RoutePair:
    """Any two image folders: how a user brings a new route.

    Ground truth, in order of precedence: an explicit VPR-Bench style file; positions
    CSVs for both traverses with ``tolerance_m``; frame alignment with ``tolerance_frames``.

    Args:
        reference_dir: folder of reference images. query_dir: folder of query images.
        pairing: how frames pair for frame-aligned ground truth: ``"index"`` (i-th file
            in sorted order with i-th file) or ``"name"`` (same file name in both folders;
            files without a partner are dropped with a warning).
        tolerance_frames: frame tolerance for frame-aligned ground truth.
        reference_positions / query_positions: CSV per traverse with header ``x,y``
            (metres) or ``lat,lon`` (degrees, projected with a shared origin).
        tolerance_m: metre tolerance (needed with positions).
        ground_truth_file: optional ``.npy`` of ``[query_index, [reference indices]]`` rows.
        train_traverses: image folders of more traverses of the reference's route, aligned
            frame by frame with it (same count, sorted order), to train the heads on.
        reference_odometry / query_odometry: CSV per traverse with header ``distance_m``,
            one row per frame (:func:`~mspr_torch.data.odometry.read_odometry_csv`):
            distance resampling then uses it rather than the positions, which stay the
            ground truth's alone.
    """
    ref_files = list_images(reference_dir)
    qry_files = list_images(query_dir)
    if pairing == "name":
        common = sorted({p.name for p in ref_files} & {p.name for p in qry_files})
        if not common:
            raise ValueError(
                f"pairing='name': no file name is in both {reference_dir} and {query_dir}"
            )
        dropped = len(ref_files) + len(qry_files) - 2 * len(common)
        if dropped:
            log.warning("pairing='name': dropped %d files without a partner", dropped)
        ref_files = [Path(reference_dir) / n for n in common]
        qry_files = [Path(query_dir) / n for n in common]
    elif pairing != "index":
        raise ValueError(f"pairing must be 'index' or 'name', got {pairing!r}")

    ref_pos = qry_pos = None
    if (reference_positions is None) != (query_positions is None):
        raise ValueError(
            "give positions CSVs for both traverses (reference_positions and query_positions) or neither"
        )
    if reference_positions is not None:
        ref_pos, qry_pos = _read_position_pair(
            reference_positions, len(ref_files), query_positions, len(qry_files)
        )
    ref_odo = None if reference_odometry is None else read_odometry_csv(reference_odometry, len(ref_files))
    qry_odo = None if query_odometry is None else read_odometry_csv(query_odometry, len(qry_files))
    ref = Route(name=Path(reference_dir).name, frames=ref_files, positions_m=ref_pos, odometry_m=ref_odo)
    qry = Route(name=Path(query_dir).name, frames=qry_files, positions_m=qry_pos, odometry_m=qry_odo)
    training = []
    for i, folder in enumerate(train_traverses):
        if Path(folder).resolve() == Path(query_dir).resolve():
            raise ValueError(f"dataset.train_traverses[{i}]={folder} is the query folder; pick another")
        training.append(Route(name=Path(folder).name, frames=list_images(folder)))

    if ground_truth_file is not None:
        gt = load_vpr_bench_mask(ground_truth_file, len(qry), len(ref))
        tol = {"file": str(ground_truth_file)}
    elif ref_pos is not None:
        if tolerance_m is None:
            raise ValueError("positions CSVs given: set dataset.tolerance_m (metres)")
        gt = metre_tolerance_mask(qry_pos, ref_pos, tolerance_m)
        tol = {"metres": float(tolerance_m)}
    else:
        if tolerance_frames is None:
            raise ValueError("no positions and no ground-truth file: set dataset.tolerance_frames")
        gt = frame_tolerance_mask(len(qry), len(ref), tolerance_frames)
        tol = {"frames": int(tolerance_frames)}
    return RoutePair(name, ref, qry, gt, tol, training=tuple(training))


def _read_position_pair(
    ref_csv: str | Path, n_ref: int, qry_csv: str | Path, n_qry: int
) -> tuple[np.ndarray, np.ndarray]:
    (ref_vals, ref_kind), (qry_vals, qry_kind) = read_positions_csv(ref_csv), read_positions_csv(qry_csv)
    for path, vals, n in ((ref_csv, ref_vals, n_ref), (qry_csv, qry_vals, n_qry)):
        if len(vals) != n:
            raise ValueError(
                f"positions CSV {path} has {len(vals)} rows but its image folder has {n} images; "
                f"expected one row per image in sorted order"
            )
    if ref_kind != qry_kind:
        raise ValueError(
            f"positions CSVs disagree: {ref_csv} is {ref_kind}, {qry_csv} is {qry_kind}"
        )
    if ref_kind == "xy":
        return ref_vals, qry_vals
    both = np.concatenate([ref_vals, qry_vals])
    origin = (float(both[:, 0].mean()), float(both[:, 1].mean()))
    return (
        latlon_to_local_metres(ref_vals[:, 0], ref_vals[:, 1], origin),
        latlon_to_local_metres(qry_vals[:, 0], qry_vals[:, 1], origin),
    )
