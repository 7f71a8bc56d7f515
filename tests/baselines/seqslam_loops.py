"""Plain-loop SeqSLAM, written after OpenSeqSLAM's MATLAB, as the reference for tests and benchmarks.

Velocities are given as integer moves over ``move_den`` (OpenSeqSLAM: moves
``vmin * ds .. vmax * ds`` over ``ds``), so ``floor(t * v)`` is exact integer
arithmetic here, independent of the floating-point rule of the batched code.
"""

from __future__ import annotations

import math

import numpy as np


def sad_loop(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(Q, D), (R, D) -> (Q, R) mean absolute differences."""
    out = np.zeros((len(query), len(ref)))
    for q in range(len(query)):
        for r in range(len(ref)):
            out[q, r] = sum(abs(float(a) - float(b)) for a, b in zip(query[q], ref[r])) / query.shape[1]
    return out


def enhance_loop(diff: np.ndarray, window: int) -> np.ndarray:
    """Local contrast enhancement along the reference axis, then shift to min 0."""
    n_q, n_r = diff.shape
    half = window // 2
    out = np.zeros_like(diff, dtype=np.float64)
    for q in range(n_q):
        for r in range(n_r):
            v = [float(diff[q, j]) for j in range(max(0, r - half), min(n_r, r + half + 1))]
            mean = sum(v) / len(v)
            std = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1))
            out[q, r] = (diff[q, r] - mean) / std if std > 0 else 0.0
    return out - out.min()


def search_loop(
    dd: np.ndarray,
    ds: int,
    moves: list[int],
    move_den: int,
    window: str,
    uniqueness_window: int,
    top_k: int,
):
    """Nested loops over query frames, starts, velocities and trajectory steps.

    Returns:
        index (Q,), score (Q,), uniqueness (Q,), ranked (Q, top_k) as numpy arrays.
    """
    n_q, n_r = dd.shape
    anchor = ds // 2 if window == "centered" else ds
    index = np.full(n_q, -1, dtype=np.int64)
    score = np.full(n_q, np.inf)
    uniq = np.full(n_q, np.inf)
    ranked = np.full((n_q, top_k), -1, dtype=np.int64)
    for q in range(anchor, n_q - (ds - anchor)):
        start_score = []
        start_v = []
        for s in range(n_r):
            best, best_m = math.inf, moves[0]
            for m in moves:
                total = 0.0
                for t in range(ds + 1):
                    r = s + (t * m) // move_den
                    if r >= n_r:
                        total = math.inf
                        break
                    total += float(dd[q - anchor + t, r])
                if total < best:
                    best, best_m = total, m
            start_score.append(best)
            start_v.append(best_m)

        def frame(s: int) -> int:
            if window == "centered":
                return min(s + anchor, n_r - 1)
            return s + (ds * start_v[s]) // move_den

        s_best = min(range(n_r), key=lambda s: (start_score[s], s))
        best = start_score[s_best]
        if not math.isfinite(best):
            continue
        outside = [start_score[s] for s in range(n_r) if abs(s - s_best) > uniqueness_window // 2]
        second = min(outside) if outside else math.inf
        index[q] = frame(s_best)
        score[q] = best
        uniq[q] = 1.0 if second == 0 else best / second
        order = sorted(range(n_r), key=lambda s: (start_score[s], s))[:top_k]
        for j, s in enumerate(order):
            if math.isfinite(start_score[s]):
                ranked[q, j] = frame(s)
    return index, score, uniq, ranked


def patch_normalise_loop(gray: np.ndarray, patch_size: int) -> np.ndarray:
    """(h, w) uint8 -> (h * w,) OpenSeqSLAM mode-1 patch normalisation, constant patch -> 127."""
    h, w = gray.shape
    out = np.zeros((h, w))
    for i in range(0, h, patch_size):
        for j in range(0, w, patch_size):
            p = gray[i : i + patch_size, j : j + patch_size].astype(np.float64)
            vals = p.ravel().tolist()
            mean = sum(vals) / len(vals)
            std = math.sqrt(sum((x - mean) ** 2 for x in vals) / (len(vals) - 1))
            for a in range(patch_size):
                for b in range(patch_size):
                    z = (p[a, b] - mean) / std if std > 0 else 0.0
                    rz = math.copysign(math.floor(abs(z) + 0.5), z)  # MATLAB round
                    out[i + a, j + b] = min(255.0, max(0.0, 127.0 + rz))
    return out.ravel()
