"""Real-route features for the verification tests and benchmark figures.

A deliberately simple feature, computed here so the tests depend only on OpenCV:
grayscale, INTER_AREA resize to 32 x 24, per-image z-score, flatten, PCA fitted on
the reference traverse only (torch.linalg.svd). Ground truth: frame-aligned, +-2 frames.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import torch

from mspr_torch.data.ground_truth import frame_tolerance_mask
from mspr_torch.eval.metrics import auc, pr_curve, recall_at_1, recall_at_100p
from mspr_torch.match import Match
from mspr_torch.paths import data_root

PAIRS = {
    "gp_day_left_day_right": ("gardens_point_walking/GardensPointWalking/day_left", "gardens_point_walking/GardensPointWalking/day_right"),
    "gp_day_right_night_right": ("gardens_point_walking/GardensPointWalking/day_right", "gardens_point_walking/GardensPointWalking/night_right"),
    "corridor": ("corridor/ref", "corridor/query"),
}


@lru_cache(maxsize=None)
def _thumbnails(folder: str) -> np.ndarray:
    paths = sorted(p for p in (data_root() / folder).iterdir() if p.suffix.lower() == ".jpg")
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise OSError(f"could not decode {p}")
        small = cv2.resize(img, (32, 24), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
        out.append((small - small.mean()) / (small.std() + 1e-8))
    return np.stack(out)


@lru_cache(maxsize=None)
def pair_features(name: str, n_components: int = 64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(query (Q, P), reference (R, P), ground truth (Q, R)) float32 PCA features."""
    ref_dir, query_dir = PAIRS[name]
    ref = torch.as_tensor(_thumbnails(ref_dir))
    query = torch.as_tensor(_thumbnails(query_dir))
    mean = ref.mean(0)
    _, _, vt = torch.linalg.svd(ref - mean, full_matrices=False)
    basis = vt[:n_components].T  # [D, P]
    gt = frame_tolerance_mask(len(query), len(ref), 2)
    return ((query - mean) @ basis).float(), ((ref - mean) @ basis).float(), gt


def scores(match: Match, gt: torch.Tensor) -> tuple[float, float, float]:
    """(R@100P, AUC, R@1)."""
    curve = pr_curve(match, gt)
    return recall_at_100p(curve), auc(curve), recall_at_1(match, gt)
