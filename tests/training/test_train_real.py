"""Real data: LMNN heads on GardensPoint day_left beat the Euclidean start.

Features are computed here (grayscale 24x32, per-frame standardised, PCA to 16-d
fitted on day_left) so the check does not depend on the feature backbones.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
import pytest
import torch

from mspr_torch.heads import HeadBank
from mspr_torch.scales import Scale, build_tilings
from mspr_torch.training import HeadTraining, knn_accuracy, split_reference, train_heads


def _frames(folder, n=200):
    out = []
    for i in range(n):
        path = folder / f"Image{i:03d}.jpg"
        if not path.is_file():
            pytest.skip(f"missing {path}")
        g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        g = cv2.resize(g, (32, 24), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
        out.append((g - g.mean()) / (g.std() + 1e-6))
    return torch.tensor(np.stack(out))


@pytest.mark.slow
def test_lmnn_beats_euclidean_on_gardens_point(gardens_point_dir, tmp_path):
    xl, xr = _frames(gardens_point_dir / "day_left"), _frames(gardens_point_dir / "day_right")
    mean = xl.mean(0)
    _, _, vh = torch.linalg.svd(xl - mean, full_matrices=False)
    fl, fr = ((xl - mean) @ vh[:16].T).float(), ((xr - mean) @ vh[:16].T).float()
    step = (fl[1:] - fl[:-1]).pow(2).sum(1).mean().sqrt()
    fl, fr = fl / step, fr / step  # mean adjacent-frame squared distance 1 (margin 1 in those units)
    scales = [Scale(6, 4), Scale(12, 4), Scale(24, 4)]
    tilings = build_tilings(scales, n_frames=200)
    labels = torch.stack([t.labels for t in tilings])  # (12, 200)
    tr, va = split_reference(200, 5)

    def accuracies(bank):
        with torch.no_grad():
            ref = bank.embed(fl[tr])
            held = knn_accuracy(bank.embed(fl[va]), ref, labels[:, va], labels[:, tr]).mean().item()
            # day_right is frame-aligned with day_left: its frame i lies in day_left's field of frame i
            other = knn_accuracy(bank.embed(fr), ref, labels, labels[:, tr]).mean().item()
        return held, other

    held0, other0 = accuracies(HeadBank(scales, 16))
    adam = functools.partial(torch.optim.Adam, lr=1e-3)
    settings = HeadTraining(optimizer=adam, batch_size=None, patience=100)
    bank = train_heads(fl, tilings, settings, output_dir=tmp_path,
                       trainer={"max_epochs": 40, "enable_progress_bar": False,
                                "enable_model_summary": False, "accelerator": "cpu"})
    held, other = accuracies(bank)
    # Measured (CPU, this setup): held-out 1-NN accuracy 0.804 (Euclidean) -> 0.827 at the
    # best epoch (~30), i.e. +2.3 points = 11 more correct of 480 (40 frames x 12 heads);
    # errors left are mostly frames next to a field boundary. Larger learning rates or
    # P = 32 overfit the 160 training frames (accuracy falls below Euclidean), which the
    # best-checkpoint selection guards against. The best epoch is chosen on these held-out
    # frames, so the day_right check below is the unbiased one: 0.496 -> 0.505 (+0.9).
    assert held >= held0 + 0.015, (held0, held)
    assert other >= other0, (other0, other)
