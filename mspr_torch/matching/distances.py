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
* :func:`sliding_zscore` z-scores each distance against a window of references
  around it, a local contrast enhancement in the spirit of SeqSLAM's (helps on routes
  with long look-alike stretches, hurts on densely sampled routes). OpenSeqSLAM's
  exact enhancement is :func:`mspr_torch.baselines.seqslam.enhance_contrast`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

# matching's distance matrices; defined once, below heads and matching
from mspr_torch.distances import (  # noqa: F401
    augment_query,
    augment_ref,
    check_frames,
    pairwise_sq_dist,
    sq_dist_from_augmented,
)


class CenteredPair(NamedTuple):
    """Query and reference features, each minus its own traverse mean."""

    query: torch.Tensor
    ref: torch.Tensor


def center_per_traverse(query: torch.Tensor, ref: torch.Tensor) -> CenteredPair:
    """Subtract each traverse's own mean feature (a feature-level normalisation).

    Args:
        query: (..., Q, D) query-traverse features. ref: (..., R, D) reference features.

    Returns:
        CenteredPair(query (..., Q, D), ref (..., R, D)).
    """
    check_frames("query", query)
    check_frames("ref", ref)
    return CenteredPair(query - query.mean(-2, keepdim=True), ref - ref.mean(-2, keepdim=True))


def zscore_rows(
    dist: torch.Tensor,
    eps: float = 1e-8,
    *,
    ignore_inf: bool = False,
    statistics: str = "sums",
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Z-score each row over its last dim: ``(d - mean) / std`` (population std).

    Used for query rows of distances over all references and for rows of window costs
    over all reference starts.

    Args:
        dist: (..., R) costs, e.g. (..., Q, R) distances or (M, K, P) window costs.
        eps: floor on the standard deviation (constant rows).
        ignore_inf: leave infinite entries out of the statistics (n is then the number
            of finite entries of the row); they stay infinite. Without it every entry
            must be finite.
        statistics: how mean and std are computed. The two agree up to rounding; each
            caller keeps its own so that its results stay the same to the last bit.
            ``"sums"``: plain sums in two passes, ``mean = sum(d) / n`` then
            ``std = |d - mean|_2 / sqrt(n)`` (faster than Welford on the CPU; used for
            window costs). ``"torch"``: :func:`torch.std_mean` (Welford; used for the
            distances of ``SequenceMatcher(zscore_rows=True)``); not with ``ignore_inf``.
        out: destination with the shape and dtype of ``dist``; ``dist`` itself
            normalises in place. None allocates the result.

    Returns:
        (..., R) normalised costs, lower is better, zero mean per row (``out`` when given).
    """
    if not isinstance(dist, torch.Tensor) or dist.ndim < 1 or not dist.is_floating_point():
        got = f"{dist.dtype} {tuple(dist.shape)}" if isinstance(dist, torch.Tensor) else type(dist)
        raise ValueError(f"dist must be a (..., R) float tensor, got {got}")
    if statistics not in ("sums", "torch"):
        raise ValueError(f"statistics must be 'sums' or 'torch', got {statistics!r}")
    if statistics == "torch":
        if ignore_inf:
            raise ValueError('ignore_inf=True needs statistics="sums"')
        std, mean = torch.std_mean(dist, dim=-1, keepdim=True, correction=0)  # [..., 1]
        x = dist - mean if out is None else torch.sub(dist, mean, out=out)
        return x.div_(std.clamp_min(eps))
    finite = torch.isfinite(dist) if ignore_inf else None
    if finite is None:
        n = dist.shape[-1]
        total = dist.sum(-1, keepdim=True)  # [..., 1]
    else:
        n = finite.sum(-1, keepdim=True).clamp_min(1).to(dist.dtype)  # [..., 1] finite entries
        total = torch.where(finite, dist, 0.0).sum(-1, keepdim=True)
    mean = total / n
    x = dist - mean if out is None else torch.sub(dist, mean, out=out)
    centred = x if finite is None else torch.where(finite, x, 0.0)
    std = torch.linalg.vector_norm(centred, dim=-1, keepdim=True) / n**0.5
    return x.div_(std.clamp_min(eps))


def sliding_zscore(dist: torch.Tensor, window: int, eps: float = 1e-8) -> torch.Tensor:
    """Z-score each entry against a sliding window of references (population std).

    Each entry is z-scored against the references centred on it (same query row):
    ``(d[q, r] - mean) / std`` over ``r - window//2 .. r + window//2`` (truncated at
    the ends), with the population std (divided by the window's count) floored at
    ``eps``, computed in the dtype of ``dist`` from windowed means of d and d^2.

    The window is the one of OpenSeqSLAM's local contrast enhancement
    (:func:`mspr_torch.baselines.seqslam.enhance_contrast`), but that function uses
    the sample std (count - 1), sets entries of constant windows to 0, shifts the
    whole matrix so that its minimum is 0 and sums in float64; the results differ.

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
