"""Metric heads and their loss: Mahalanobis heads, the head bank, LMNN."""

from mspr_torch.heads.bank import HeadBank
from mspr_torch.heads.lmnn import LMNNLoss
from mspr_torch.heads.mahalanobis import MahalanobisHead, identity_init, shrink_toward_euclidean
from mspr_torch.heads.neighbours import (
    ImpostorCandidates,
    select_impostor_candidates,
    select_nearest_impostors,
    select_target_neighbours,
)

__all__ = [
    "HeadBank",
    "ImpostorCandidates",
    "LMNNLoss",
    "MahalanobisHead",
    "identity_init",
    "select_impostor_candidates",
    "select_nearest_impostors",
    "select_target_neighbours",
    "shrink_toward_euclidean",
]
