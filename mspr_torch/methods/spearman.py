"""Single-frame nearest neighbour under Spearman's rank correlation (Fazl-Ersi & Tsotsos 2012).

HOUP's place recognition rule: a query frame takes the reference frame whose
descriptor has the largest Spearman rank correlation with its own, i.e. the
smallest distance ``1 - rho``. Each descriptor is replaced by the ranks of its
values (ties share their average rank, as ``scipy.stats.rankdata``); rho is then
the Pearson correlation of two rank vectors. Ranking makes the rule blind to any
monotonic change of the values, the invariance the paper wants under illumination.
"""

from __future__ import annotations

import torch

from mspr_torch.baselines.nearest import check_nearest_args, nearest_by
from mspr_torch.match import Match
from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput, MethodResult


def average_ranks(x: torch.Tensor) -> torch.Tensor:
    """Ranks of each row's values, 1-based, ties averaged (``scipy.stats.rankdata``).

    Args:
        x: (N, D) values.

    Returns:
        (N, D) ranks in [1, D], float64 (float32 holds them exactly too, but the
        averages of ties are halves, kept exact either way).
    """
    ordered = x.sort(dim=1).values.contiguous()  # [N,D]
    values = x.contiguous()
    below = torch.searchsorted(ordered, values, right=False)  # values strictly smaller
    upto = torch.searchsorted(ordered, values, right=True)  # values smaller or equal
    return (below + upto + 1).to(torch.float64) / 2  # mean of the 1-based ranks below+1..upto


def _standardised_ranks(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(N, D) -> (N, D) ranks centred and scaled to unit norm; constant rows become 0."""
    ranks = average_ranks(x)
    centred = ranks - ranks.mean(dim=1, keepdim=True)
    norm = centred.norm(dim=1, keepdim=True)
    return torch.where(norm > 0, centred / norm.clamp_min(1e-300), 0.0).to(dtype)


def spearman_nearest_neighbour(
    query_feats: torch.Tensor,
    ref_feats: torch.Tensor,
    k: int = 5,
    *,
    chunk_size: int | None = None,
) -> Match:
    """Reference frame of largest Spearman rank correlation for every query frame.

    A frame whose values are all equal has no ranking; its correlation with
    anything is taken as 0 (scipy returns NaN there).

    Args:
        query_feats: (Q, E) query features.
        ref_feats: (R, E) reference features (moved to the device of ``query_feats``).
        k: length of the ranked shortlist (>= 1); padded with -1 when R < k.
        chunk_size: query frames per correlation block (default: about 2^24 / R).

    Returns:
        :class:`Match` with (Q,) index of the best reference frame, (Q,) cost =
        ``1 - rho`` in [0, 2] (lower = more confident), (Q, k) ranked references.
    """
    check_nearest_args(query_feats, ref_feats, k, chunk_size, min_dim=2, min_dim_reason="Spearman correlation")
    dtype = query_feats.dtype if query_feats.is_floating_point() else torch.float32
    device = query_feats.device
    ref = _standardised_ranks(ref_feats.to(device), dtype)  # [R,E]

    def distances(rows: slice) -> torch.Tensor:
        q = _standardised_ranks(query_feats[rows], dtype)  # [Qc,E]
        return (1.0 - q @ ref.T).clamp_(0.0, 2.0)  # [Qc,R] 1 - rho

    return nearest_by(distances, query_feats.shape[0], ref.shape[0], k, dtype, device, chunk_size=chunk_size)


class SpearmanNearestNeighbour(Method):
    """Nearest reference frame by Spearman rank correlation, no sequence.

    Works with any backbone, on the features every method gets: the run's PCA
    features (:class:`~mspr_torch.methods.inputs.MethodInputs` carries no raw backbone
    output), centred per traverse when ``pipeline.center_per_traverse`` is on. For
    ``features=houp`` these are the paper's final descriptor, every block reduced by
    PCA and scaled to [0, 1] on the reference (the centring is a per-dimension shift,
    which moves ranks; turn it off to rank the descriptor as the paper does).

    Args:
        k: length of the ranked shortlist (recall@K).
    """

    def __init__(self, *, k: int = 5) -> None:
        self.k = int(k)

    def run(self, name: str, inputs: MethodInputs) -> MethodOutput:
        match = spearman_nearest_neighbour(inputs.query, inputs.reference, k=self.k)
        return MethodOutput((MethodResult(name, match.cpu()),))
