"""Squared Euclidean distances between rows, batched over leading dims.

A Mahalanobis head maps features to embeddings ``y = L x``, so the squared
Mahalanobis distance ``(x - z)^T L^T L (x - z)`` is the squared Euclidean distance of
the embeddings. Both forms here expand it as ``|a|^2 + |b|^2 - 2 a.b`` and never go
pair by pair; they differ in where the norms are added, hence in rounding:

* :func:`pairwise_sq_dist` (matching): one matrix product of augmented rows
  ``[-2 q, |q|^2, 1] . [r, 1, |r|^2]`` (:func:`augment_query`, :func:`augment_ref`,
  :func:`sq_dist_from_augmented`), so the norms come out of the product with no
  extra pass over the (Q, R) result;
* :func:`gram_sq_dist` (target-neighbour selection, :class:`MahalanobisHead`): the
  product ``a b^T`` first, the norms added to it elementwise.

Each caller keeps its form, so that results computed with it stay reproducible to
the last bit (on one machine and BLAS library: :mod:`mspr_torch.matmul`). This module
depends on torch and that one: ``heads`` and ``matching`` both use it.
"""

from __future__ import annotations

import torch

from mspr_torch import matmul


def check_frames(name: str, x: torch.Tensor) -> None:
    """ValueError unless ``x`` is a floating-point (..., N, E) tensor of N frames."""
    if not isinstance(x, torch.Tensor) or x.ndim < 2:
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must be a (..., N, E) tensor, got {got}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {x.dtype}")


def check_finite_frames(name: str, x: torch.Tensor) -> None:
    """ValueError unless ``x`` is a (..., N, E) floating-point tensor of finite values.

    The message names ``name``, the first frame (index along N) holding a NaN or inf and
    how many frames do. One pass over ``x`` (and a device sync): for inputs checked once
    per run, not for every distance call.
    """
    check_frames(name, x)
    bad = ~torch.isfinite(x)
    if not bool(bad.any()):
        return
    frames = bad.reshape(-1, *x.shape[-2:]).any(dim=-1).any(dim=0)  # (N,) frame holds one
    idx = torch.nonzero(frames).flatten().tolist()
    first = idx[0]
    kinds = " and ".join(k for k, t in (("NaN", torch.isnan(x)), ("inf", torch.isinf(x))) if bool(t.any()))
    raise ValueError(
        f"{name} hold {kinds}: first at frame {first}, {len(idx)} of {x.shape[-2]} frames affected; "
        f"expected finite features (a corrupt image, a broken backbone or an overflow upstream)"
    )


def _check_pair(query: torch.Tensor, ref: torch.Tensor) -> None:
    """ValueError unless query (..., Q, E) and ref (..., R, E) are floating point and share
    leading dims, E, dtype and device."""
    check_frames("query", query)
    check_frames("ref", ref)
    q, r = query, ref
    if (q.shape[:-2], q.shape[-1]) != (r.shape[:-2], r.shape[-1]):
        raise ValueError(f"query (..., Q, E) and ref (..., R, E) must share leading dims and E, "
                         f"got query {tuple(q.shape)} and ref {tuple(r.shape)}")
    if (q.dtype, q.device) != (r.dtype, r.device):
        raise ValueError(f"query and ref must share dtype and device, got {q.dtype}/{q.device} "
                         f"and {r.dtype}/{r.device}")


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
    dist = matmul.bmm(query_aug, ref_aug.transpose(1, 2), out=out)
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
    _check_pair(query, ref)
    lead = query.shape[:-2]
    q = query.reshape(-1, *query.shape[-2:])  # [..., Q, E] -> [B, Q, E]
    r = ref.reshape(-1, *ref.shape[-2:])  # [..., R, E] -> [B, R, E]
    dist = sq_dist_from_augmented(augment_query(q), augment_ref(r))  # [B, Q, R]
    return dist.reshape(*lead, q.shape[-2], r.shape[-2])


def gram_sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances from the product ``a b^T`` plus the row norms.

    ``|a|^2 + |b|^2 - 2 a b^T``: one (batched) matrix product, then the norms added
    elementwise, clamped at 0 in place. Unlike :func:`pairwise_sq_dist` the inputs are
    not checked, and leading dims broadcast as in ``torch.matmul``.

    Args:
        a: (..., Q, E).  b: (..., R, E).

    Returns:
        (..., Q, R) squared distances, clamped at 0; lower is closer.
    """
    sq_a = (a * a).sum(-1)  # (..., Q)
    sq_b = (b * b).sum(-1)  # (..., R)
    d = sq_a.unsqueeze(-1) + sq_b.unsqueeze(-2) - 2.0 * (a @ b.transpose(-1, -2))
    return d.clamp_min_(0.0)
