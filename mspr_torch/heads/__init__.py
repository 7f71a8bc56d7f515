"""Metric heads and their loss: Mahalanobis heads, the head bank, LMNN."""

from mspr_torch.heads.bank import HeadBank
from mspr_torch.heads.lmnn import (
    ImpostorCandidates,
    LMNNLoss,
    select_impostor_candidates,
    select_target_neighbours,
)
from mspr_torch.heads.mahalanobis import MahalanobisHead, identity_init, pairwise_sq_dist

__all__ = [
    "HeadBank",
    "ImpostorCandidates",
    "LMNNLoss",
    "MahalanobisHead",
    "identity_init",
    "pairwise_sq_dist",
    "select_impostor_candidates",
    "select_target_neighbours",
]
