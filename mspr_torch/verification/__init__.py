"""Coarse-to-fine multi-scale verification (Chen et al. 2016, §3.6, Algorithm 2)."""

from mspr_torch.verification.coarse_to_fine import MODES, CoarseToFine, MultiScaleMatch

__all__ = ["MODES", "CoarseToFine", "MultiScaleMatch"]
