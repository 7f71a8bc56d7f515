"""A Mahalanobis metric head: ``x -> L x``, so that d(x, y) = ||L (x - y)||^2.

One head per (scale, offset) tiling (Chen et al. 2016, §3.3): the squared
Mahalanobis distance with M = L^T L is the squared Euclidean distance of the
embeddings ``L x``. The head knows nothing of losses (see :mod:`.lmnn`).
"""

from __future__ import annotations

import torch
from torch import nn

from mspr_torch.distances import gram_sq_dist


def identity_init(out_dim: int, in_dim: int, dtype: torch.dtype | None = None) -> torch.Tensor:
    """(E, P) initial L: the identity, or its first E rows when E < P.

    With the square identity the metric starts Euclidean. With E < P the start is
    the Euclidean distance on the first E coordinates, which after PCA are the E
    leading principal components.
    """
    if out_dim > in_dim:
        raise ValueError(f"out_dim must be <= in_dim ({in_dim}), got {out_dim}")
    return torch.eye(out_dim, in_dim, dtype=dtype)


def shrink_toward_euclidean(L: torch.Tensor, alpha: torch.Tensor | float) -> torch.Tensor:
    """Heads moved back toward the Euclidean metric: (1 - alpha) s I + alpha L.

    ``s`` is each head's own scale, ||L||_F / sqrt(E), so that shrinking changes the
    metric's shape, not its size (learned heads grow in scale; the matching z-scores
    away any common scale). alpha = 1 is L unchanged, alpha = 0 the Euclidean metric
    (on the first E coordinates when E < P).

    Args:
        L: (H, E, P) or (E, P) head matrices.
        alpha: (H,) per head, or a scalar, each in [0, 1].

    Returns:
        A new tensor shaped like ``L``.
    """
    squeeze = L.ndim == 2
    Lb = L.unsqueeze(0) if squeeze else L  # (H, E, P)
    h, e, p = Lb.shape
    a = torch.as_tensor(alpha, dtype=Lb.dtype, device=Lb.device).reshape(-1)
    if a.numel() == 1:
        a = a.expand(h)
    if a.shape != (h,):
        raise ValueError(f"alpha must be a scalar or ({h},), got {tuple(a.shape)}")
    if bool(((a < 0) | (a > 1)).any()):
        raise ValueError(f"alpha must be in [0, 1], got {a.tolist()}")
    scale = Lb.flatten(1).norm(dim=1) / e**0.5  # (H,)
    eye = identity_init(e, p, dtype=Lb.dtype).to(Lb.device)
    out = (1 - a)[:, None, None] * scale[:, None, None] * eye + a[:, None, None] * Lb
    out = torch.where((a == 1)[:, None, None], Lb, out)  # exactly L where nothing is shrunk
    return out[0] if squeeze else out


class MahalanobisHead(nn.Module):
    """Linear metric head: (N, P) features -> (N, E) embeddings ``x @ L.T``.

    Args:
        in_dim: P, feature dimension.
        out_dim: E; None for a square L (E = P); E < P gives a low-rank metric.

    Attributes:
        L: (E, P) parameter, initialised by :func:`identity_init` so the
            distance starts Euclidean.
    """

    def __init__(self, in_dim: int, out_dim: int | None = None) -> None:
        super().__init__()
        if in_dim < 1:
            raise ValueError(f"in_dim must be >= 1, got {in_dim}")
        out_dim = in_dim if out_dim is None else out_dim
        if not 1 <= out_dim <= in_dim:
            raise ValueError(f"out_dim must be in 1..in_dim={in_dim}, got {out_dim}")
        self.in_dim = in_dim
        self.out_dim = out_dim
        self.L = nn.Parameter(identity_init(out_dim, in_dim))

    @classmethod
    def from_matrix(cls, L: torch.Tensor) -> "MahalanobisHead":
        """A head holding a copy of a given (E, P) matrix."""
        if L.ndim != 2:
            raise ValueError(f"L must be (E, P), got shape {tuple(L.shape)}")
        head = cls(L.shape[1], L.shape[0])
        head.L = nn.Parameter(L.detach().clone())  # keeps L's dtype and device
        return head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Args: x: (N, P) features.  Returns: (N, E) embeddings."""
        if x.ndim != 2 or x.shape[1] != self.in_dim:
            raise ValueError(f"x must be (N, {self.in_dim}), got {tuple(x.shape)}")
        return x @ self.L.T

    def metric(self) -> torch.Tensor:
        """(P, P) positive semi-definite M = L^T L."""
        return self.L.T @ self.L

    def distance(self, query: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        """Args: query: (Q, P).  ref: (R, P).  Returns: (Q, R) squared Mahalanobis distances."""
        return gram_sq_dist(self(query), self(ref))

    def extra_repr(self) -> str:
        return f"in_dim={self.in_dim}, out_dim={self.out_dim}"
