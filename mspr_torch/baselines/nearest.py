"""Single-frame nearest-neighbour matching, the sequence-free baseline.

Each query frame is matched to the reference frame at the smallest squared
Euclidean distance in feature space (PCA features, learned embeddings, ...), with
no temporal information; the distance to that neighbour is the cost used for
precision-recall. Distances are computed in chunks of query frames, so memory
stays bounded for long routes; device and dtype follow the inputs.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from mspr_torch.match import Match

# Elements of one (Qc, R) distance block; about 64 MiB in float32.
_CHUNK_ELEMENTS = 1 << 24


def nearest_neighbour(
    query_feats: torch.Tensor,
    ref_feats: torch.Tensor,
    k: int = 5,
    *,
    chunk_size: int | None = None,
) -> Match:
    """Nearest reference frame of every query frame by squared Euclidean distance.

    Distances use ``|q|^2 + |r|^2 - 2 q.r`` (one matrix product per chunk), clamped
    at 0; use float64 inputs where near-ties must be resolved exactly.

    Args:
        query_feats: (Q, E) query features.
        ref_feats: (R, E) reference features (moved to the device and dtype of
            ``query_feats``).
        k: length of the ranked shortlist (>= 1); padded with -1 when R < k.
        chunk_size: query frames per distance block (default: about 2^24 / R).

    Returns:
        :class:`Match` with (Q,) index of the nearest reference frame, (Q,) cost =
        its squared distance (lower = more confident) and (Q, k) ranked references,
        nearest first.
    """
    check_nearest_args(query_feats, ref_feats, k, chunk_size)
    if not query_feats.is_floating_point():
        query_feats = query_feats.float()
    ref = ref_feats.to(device=query_feats.device, dtype=query_feats.dtype)
    ref_sq = (ref * ref).sum(dim=1)  # (R,)

    def distances(rows: slice) -> torch.Tensor:
        q = query_feats[rows]
        return ((q * q).sum(dim=1, keepdim=True) + ref_sq - 2.0 * (q @ ref.T)).clamp_min_(0.0)  # (Qc, R)

    return nearest_by(distances, query_feats.shape[0], ref.shape[0], k, query_feats.dtype, query_feats.device,
                      chunk_size=chunk_size)


def check_nearest_args(
    query_feats: torch.Tensor, ref_feats: torch.Tensor, k: int, chunk_size: int | None, *, min_dim: int = 1,
    min_dim_reason: str = "",
) -> None:
    """ValueError unless features are (Q, E) and (R >= 1, E >= ``min_dim``), k >= 1, chunk_size >= 1 or None."""
    if query_feats.ndim != 2 or ref_feats.ndim != 2 or query_feats.shape[1] != ref_feats.shape[1]:
        raise ValueError(
            f"query_feats and ref_feats must be (Q, E) and (R, E) with the same E, got "
            f"{tuple(query_feats.shape)} and {tuple(ref_feats.shape)}"
        )
    if ref_feats.shape[0] == 0:
        raise ValueError("ref_feats must hold at least one reference frame, got R = 0")
    if query_feats.shape[1] < min_dim:
        raise ValueError(f"{min_dim_reason} needs E >= {min_dim} values per frame, got E = {query_feats.shape[1]}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if chunk_size is not None and chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1 or None, got {chunk_size}")


def nearest_by(
    distances: Callable[[slice], torch.Tensor],
    n_query: int,
    n_ref: int,
    k: int,
    dtype: torch.dtype,
    device: torch.device,
    *,
    chunk_size: int | None = None,
) -> Match:
    """The k nearest reference frames of every query frame under a given distance.

    Args:
        distances: ``rows -> (Qc, R)`` distances of the query frames ``rows`` (a slice)
            to every reference frame; called once per chunk of query frames.
        n_query: Q. n_ref: R. k: shortlist length (padded with -1 when R < k).
        dtype, device: of the costs.
        chunk_size: query frames per block (default: about 2^24 / R).

    Returns:
        :class:`Match` with (Q,) nearest index, (Q,) cost (its distance), (Q, k) ranked.
    """
    kk = min(k, n_ref)
    chunk = chunk_size or max(1, _CHUNK_ELEMENTS // n_ref)
    cost = torch.empty(n_query, dtype=dtype, device=device)
    ranked = torch.full((n_query, k), -1, dtype=torch.long, device=device)
    for a in range(0, n_query, chunk):
        top_dist, top_idx = distances(slice(a, a + chunk)).topk(kk, dim=1, largest=False)  # sorted
        cost[a : a + chunk] = top_dist[:, 0]
        ranked[a : a + chunk, :kk] = top_idx
    return Match(ranked[:, 0].clone(), cost, ranked)
