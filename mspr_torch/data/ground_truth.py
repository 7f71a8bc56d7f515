"""Ground truth in its three forms, each producing a (Q, R) bool mask.

1. frame-aligned with a tolerance in frames (GardensPoint, Nordland, Corridor);
2. positions with a tolerance in metres (Eynsham 40 m, St Lucia);
3. an explicit file (VPR-Bench ``ground_truth_new.npy``: an object array of
   ``[query_index, [reference indices]]`` whose indices can run past the end).
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np
import torch

log = logging.getLogger(__name__)


def frame_tolerance_mask(n_query: int, n_reference: int, tolerance_frames: int) -> torch.Tensor:
    """Frame-aligned ground truth: query q matches reference r when |q - r| <= tolerance.

    Args:
        n_query: Q. n_reference: R, must equal Q (frame-aligned traverses).
        tolerance_frames: non-negative tolerance in frames.

    Returns:
        (Q, R) bool mask.
    """
    if n_query != n_reference:
        raise ValueError(
            f"frame-aligned ground truth needs as many query as reference frames, got "
            f"{n_query} query vs {n_reference} reference frames; use a positions CSV "
            f"(metre tolerance) or an explicit ground-truth file for traverses of different length"
        )
    if tolerance_frames < 0:
        raise ValueError(f"tolerance_frames must be >= 0, got {tolerance_frames}")
    q = torch.arange(n_query)[:, None]
    r = torch.arange(n_reference)[None, :]
    return (q - r).abs() <= tolerance_frames


def metre_tolerance_mask(
    query_positions_m: np.ndarray, reference_positions_m: np.ndarray, tolerance_m: float
) -> torch.Tensor:
    """Position ground truth: query q matches reference r within ``tolerance_m`` metres.

    Args:
        query_positions_m: (Q, 2) metres. reference_positions_m: (R, 2) metres.
        tolerance_m: radius in metres (> 0).

    Returns:
        (Q, R) bool mask.
    """
    if tolerance_m <= 0:
        raise ValueError(f"tolerance_m must be > 0, got {tolerance_m}")
    q = torch.as_tensor(np.asarray(query_positions_m, dtype=np.float64))
    r = torch.as_tensor(np.asarray(reference_positions_m, dtype=np.float64))
    return torch.cdist(q, r) <= tolerance_m


def load_vpr_bench_mask(path: str | Path, n_query: int, n_reference: int) -> torch.Tensor:
    """Explicit ground truth from a VPR-Bench ``ground_truth_new.npy``.

    Indices outside 0..R-1 are clipped with a warning (VPR-Bench's GardensPoint
    file lists 200 and 201 for a 200-frame route).

    Args:
        path: the ``.npy`` object array of rows ``[query_index, [reference indices]]``.
        n_query: Q. n_reference: R.

    Returns:
        (Q, R) bool mask.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: naming the file, when it is not a readable ``.npy`` array of rows, a
            row is not ``[query_index, [reference indices]]`` of whole numbers, or a query
            index lies outside 0..Q-1 (the row and the index named).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ground-truth file not found: {path}")
    try:
        rows = np.load(path, allow_pickle=True)
    except Exception as exc:  # numpy raises several types for corrupt files
        raise ValueError(f"could not read ground-truth file {path}: {exc}") from exc
    if not isinstance(rows, np.ndarray) or rows.ndim == 0:
        # a pickled dict or scalar, or an .npz archive: nothing to iterate row by row
        raise ValueError(
            f"{path}: expected an array of rows [query_index, [reference indices]], "
            f"got {type(rows).__name__}{'' if not isinstance(rows, np.ndarray) else ' of shape ()'}"
        )
    mask = torch.zeros(n_query, n_reference, dtype=torch.bool)
    n_clipped = 0
    for row_i, row in enumerate(rows):
        q, refs = _gt_row(path, row_i, row)
        if not 0 <= q < n_query:
            raise ValueError(
                f"{path}: row {row_i} names query index {q}, outside 0..{n_query - 1} "
                f"(the query traverse has {n_query} frames)"
            )
        inside = (refs >= 0) & (refs < n_reference)
        n_clipped += int((~inside).sum())
        mask[q, torch.as_tensor(refs[inside])] = True
    if n_clipped:
        warnings.warn(
            f"{path}: clipped {n_clipped} reference indices outside 0..{n_reference - 1}",
            stacklevel=2,
        )
    return mask


def _gt_row(path: Path, row_i: int, row) -> tuple[int, np.ndarray]:
    """(query index, (K,) int64 reference indices) of one ground-truth row, checked."""
    try:
        q_raw = np.asarray(row[0])
        refs_raw = np.atleast_1d(np.asarray(row[1]))
        if q_raw.ndim != 0 or refs_raw.ndim != 1:
            raise ValueError("shape")
        q_val = float(q_raw)
        refs_f = refs_raw.astype(np.float64) if refs_raw.size else np.zeros(0)
    except Exception as exc:
        raise ValueError(
            f"{path}: row {row_i} is not [query_index, [reference indices]]: {row!r}"
        ) from exc
    # Fractional indices would be truncated silently by an integer cast: refuse them.
    if not q_val.is_integer() or not np.all(np.mod(refs_f, 1) == 0):
        raise ValueError(
            f"{path}: row {row_i} holds non-integer indices ({row!r}); expected whole frame numbers"
        )
    return int(q_val), refs_f.astype(np.int64)
