"""Frame-to-frame distances and their normalisation (Chen et al. 2016, §3.5).

Each metric head maps features to embeddings ``y = L x``, so the squared
Mahalanobis distance ``(x - z)^T L^T L (x - z)`` is the squared Euclidean distance
between embeddings. All query/reference pairs are computed as one matrix product
per head (``|a|^2 + |b|^2 - 2 a.b``, batched over heads, with the norms folded into
the product as two extra coordinates), never pair by pair.

Normalisations offered here, all optional:

* :func:`center_per_traverse` subtracts each traverse's own mean feature (removes the
  global appearance shift between e.g. day and night traverses);
* :func:`zscore_rows` z-scores each query frame's distances over all references;
* :func:`local_contrast` is SeqSLAM's local contrast enhancement along the
  reference axis (helps on routes with long look-alike stretches, hurts on densely
  sampled routes).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F


class CenteredPair(NamedTuple):
    """Query and reference features, each minus its own traverse mean."""

    query: torch.Tensor
    ref: torch.Tensor


def _check_emb(name: str, x: torch.Tensor) -> None:
    if not isinstance(x, torch.Tensor) or x.ndim < 2:
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a (..., N, E) tensor, got {got}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {x.dtype}")


def check_pair(query: torch.Tensor, ref: torch.Tensor) -> None:
    """ValueError unless query (..., Q, E) and ref (..., R, E) share leading dims, E, dtype, device."""
    _check_emb("query", query)
    _check_emb("ref", ref)
    if query.shape[:-2] != ref.shape[:-2] or query.shape[-1] != ref.shape[-1]:
        raise ValueError(
            f"query (..., Q, E) and ref (..., R, E) must share leading dims and E, got "
            f"query {tuple(query.shape)} and ref {tuple(ref.shape)}"
        )
    if ref.dtype != query.dtype or ref.device != query.device:
        raise ValueError(
            f"query and ref must share dtype and device, got {query.dtype}/{query.device} "
            f"and {ref.dtype}/{ref.device}"
        )


def augment_query(query: torch.Tensor) -> torch.Tensor:
    """(..., Q, E) -> (..., Q, E + 2) rows ``[-2 q, |q|^2, 1]`` (see :func:`augment_ref`)."""
    sq = (query * query).sum(-1, keepdim=True)  # [..., Q, 1]
    return torch.cat([query * -2, sq, torch.ones_like(sq)], dim=-1)


def augment_ref(ref: torch.Tensor) -> torch.Tensor:
    """(..., R, E) -> (..., R, E + 2) rows ``[r, 1, |r|^2]``.

    ``augment_query(q) @ augment_ref(r).T = |q|^2 + |r|^2 - 2 q.r``: the whole squared
    distance comes out of one matrix product, with no pass over the (Q, R) result to
    add the norms.
    """
    sq = (ref * ref).sum(-1, keepdim=True)  # [..., R, 1]
    return torch.cat([ref, torch.ones_like(sq), sq], dim=-1)


def sq_dist_from_augmented(
    query_aug: torch.Tensor, ref_aug: torch.Tensor, out: torch.Tensor | None = None
) -> torch.Tensor:
    """Squared distances from :func:`augment_query` / :func:`augment_ref` rows, clamped at 0.

    Args:
        query_aug: (B, Q, E + 2). ref_aug: (B, R, E + 2).
        out: optional (B, Q, R) destination (a view with unit column stride is fine).

    Returns:
        (B, Q, R) squared distances (``out`` when given).
    """
    # NT product, as torch.mm(q, r.T): ref_aug stays row-major.
    dist = torch.bmm(query_aug, ref_aug.transpose(1, 2), out=out)
    return dist.clamp_min_(0)


def pairwise_sq_dist(query: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances between all query and reference embeddings.

    One (batched) matrix product of augmented rows ``[-2 q, |q|^2, 1] . [r, 1, |r|^2]``
    = ``|q|^2 + |r|^2 - 2 q r^T`` (E + 2 instead of E multiply-adds per entry, and no
    extra pass to add the norms), clamped at 0 in place (rounding can make the
    expansion slightly negative for near-identical vectors). The rounding error is
    about ``E * eps * (|q|^2 + |r|^2)``, as for any expansion-based distance.

    Args:
        query: (..., Q, E) query embeddings (e.g. (M, Q, E) for M offset heads).
        ref: (..., R, E) reference embeddings with the same leading dims.

    Returns:
        (..., Q, R) squared distances, dtype and device of the inputs; lower is closer.
    """
    check_pair(query, ref)
    lead = query.shape[:-2]
    q = query.reshape(-1, *query.shape[-2:])  # [..., Q, E] -> [B, Q, E]
    r = ref.reshape(-1, *ref.shape[-2:])  # [..., R, E] -> [B, R, E]
    dist = sq_dist_from_augmented(augment_query(q), augment_ref(r))  # [B, Q, R]
    return dist.reshape(*lead, q.shape[-2], r.shape[-2])


def center_per_traverse(query: torch.Tensor, ref: torch.Tensor) -> CenteredPair:
    """Subtract each traverse's own mean feature (a feature-level normalisation).

    Args:
        query: (..., Q, D) query-traverse features. ref: (..., R, D) reference features.

    Returns:
        CenteredPair(query (..., Q, D), ref (..., R, D)).
    """
    _check_emb("query", query)
    _check_emb("ref", ref)
    return CenteredPair(query - query.mean(-2, keepdim=True), ref - ref.mean(-2, keepdim=True))


def zscore_rows(dist: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Z-score each query row over all references: ``(d - mean_r) / std_r``.

    Args:
        dist: (..., Q, R) costs.
        eps: floor on the standard deviation (constant rows).

    Returns:
        (..., Q, R) normalised costs (lower is better, zero mean per row).
    """
    if dist.ndim < 2:
        raise ValueError(f"dist must be (..., Q, R), got {tuple(dist.shape)}")
    std, mean = torch.std_mean(dist, dim=-1, keepdim=True, correction=0)
    return (dist - mean) / std.clamp_min(eps)


def local_contrast(dist: torch.Tensor, window: int, eps: float = 1e-8) -> torch.Tensor:
    """SeqSLAM local contrast enhancement along the reference axis.

    Each entry is z-scored against the ``window`` references centred on it (same
    query row): ``(d[q, r] - mean) / std`` over ``r - window//2 .. r + window//2``
    (truncated at the ends).

    Args:
        dist: (..., Q, R) costs.
        window: odd-or-even neighbourhood length in reference frames, >= 2.
        eps: floor on the local standard deviation.

    Returns:
        (..., Q, R) locally normalised costs.
    """
    if window < 2:
        raise ValueError(f"local contrast window must be >= 2 frames, got {window}")
    if dist.ndim < 2:
        raise ValueError(f"dist must be (..., Q, R), got {tuple(dist.shape)}")
    shape = dist.shape
    x = dist.reshape(-1, 1, shape[-1])  # [..., Q, R] -> [B*Q, 1, R]
    half = window // 2
    k = 2 * half + 1
    ones = torch.ones_like(x)
    # Sums over the truncated window via zero-padded pooling, divided by true counts.
    count = F.avg_pool1d(ones, k, stride=1, padding=half, count_include_pad=True)
    mean = F.avg_pool1d(x, k, stride=1, padding=half, count_include_pad=True) / count
    mean_sq = F.avg_pool1d(x * x, k, stride=1, padding=half, count_include_pad=True) / count
    std = (mean_sq - mean * mean).clamp_min(0).sqrt()
    return ((x - mean) / std.clamp_min(eps)).reshape(shape)
