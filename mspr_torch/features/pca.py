"""PCA fitted on the reference traverse: (N, D) -> (N, P).

Chen et al. reduce every whole-image descriptor with PCA learned on the
reference traverse only, keeping the components that explain about 90% of the
variance, before learning the per-scale LMNN metrics. The basis is a set of
buffers, so it moves with ``.to(device)`` and saves with ``state_dict``; loading
a state_dict into an unfitted :class:`PCA` resizes the buffers.
"""

from __future__ import annotations

import torch
from torch import nn

_BUFFERS = ("mean", "components", "scale", "explained_variance", "explained_variance_ratio")


class PCA(nn.Module):
    """Principal component projection with optional whitening.

    ``forward(x) = ((x - mean) @ components.T) * scale`` where ``scale`` is 1, or
    ``1 / sqrt(eigenvalue)`` when whitening (eigenvalues below ``eps`` times the
    largest are clamped to it, so near-null directions are not blown up).

    Args:
        n_components: number of components P to keep, or None to use ``variance_fraction``.
        variance_fraction: with ``n_components=None``, keep the fewest components whose
            eigenvalues sum to at least this fraction of the total variance, in (0, 1].
        whiten: scale each component to unit variance on the fitted data.
        eps: relative eigenvalue floor for whitening.

    Buffers (after fit): ``mean`` (D,), ``components`` (P, D) orthonormal rows,
    ``scale`` (P,), ``explained_variance`` (P,) eigenvalues (unbiased, N-1),
    ``explained_variance_ratio`` (P,). Stored in float64; ``forward`` casts them
    to the input's dtype and device.
    """

    def __init__(
        self,
        *,
        n_components: int | None = None,
        variance_fraction: float | None = 0.9,
        whiten: bool = False,
        eps: float = 1e-10,
    ) -> None:
        super().__init__()
        if n_components is not None and int(n_components) < 1:
            raise ValueError(f"n_components must be >= 1 or None, got {n_components}")
        if n_components is None and (
            variance_fraction is None or not 0.0 < float(variance_fraction) <= 1.0
        ):
            raise ValueError(
                f"variance_fraction must be in (0, 1] when n_components is None, "
                f"got {variance_fraction}"
            )
        self.n_components = None if n_components is None else int(n_components)
        self.variance_fraction = None if variance_fraction is None else float(variance_fraction)
        self.whiten = bool(whiten)
        self.eps = float(eps)
        for name in _BUFFERS:
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))

    @property
    def is_fitted(self) -> bool:
        return self.components.numel() > 0

    @property
    def in_dim(self) -> int:
        """D, the feature dimension fitted on."""
        self._check_fitted()
        return self.components.shape[1]

    @property
    def out_dim(self) -> int:
        """P, the number of kept components."""
        self._check_fitted()
        return self.components.shape[0]

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> PCA:
        """Fit on the reference features.

        Args:
            x: (N, D) features, N >= 2.

        Returns:
            self, fitted (buffers on ``x``'s device).

        Raises:
            ValueError: ``x`` is not (N >= 2, D), holds NaN or inf (the first bad row and
                column named), has zero variance, or has fewer than ``n_components`` dims.
        """
        if x.ndim != 2 or x.shape[0] < 2:
            raise ValueError(f"x must be (N, D) with N >= 2, got {tuple(x.shape)}")
        bad = ~torch.isfinite(x)
        if bad.any():
            rows = bad.any(dim=1).nonzero().flatten()
            first = int(rows[0])
            col = int(bad[first].nonzero()[0])
            raise ValueError(
                f"x contains NaN or inf: first at row (frame) {first}, column {col} "
                f"({float(x[first, col])}); {rows.numel()} of {x.shape[0]} rows affected. "
                f"PCA needs finite features"
            )
        n = x.shape[0]
        x64 = x.to(torch.float64)
        mean = x64.mean(dim=0)
        # Thin SVD of the centred data: rows of vh are the principal axes.
        _, sing, vh = torch.linalg.svd(x64 - mean, full_matrices=False)  # vh: [min(N,D), D]
        eig = sing.square() / (n - 1)
        total = eig.sum()
        if total <= 0:
            raise ValueError("x has zero variance; PCA is undefined")
        ratio = eig / total
        if self.n_components is not None:
            if self.n_components > vh.shape[0]:
                raise ValueError(
                    f"n_components={self.n_components} exceeds min(N, D) = {vh.shape[0]} "
                    f"for x of shape {tuple(x.shape)}"
                )
            p = self.n_components
        else:
            # fewest components reaching the fraction (small tolerance for round-off)
            cum = torch.cumsum(ratio, dim=0)
            p = int(torch.searchsorted(cum, cum.new_tensor(self.variance_fraction - 1e-12))) + 1
            p = min(p, vh.shape[0])
        comps = vh[:p]
        # Deterministic sign: the largest-magnitude entry of each component is positive.
        idx = comps.abs().argmax(dim=1, keepdim=True)
        comps = comps * torch.sign(comps.gather(1, idx))
        if self.whiten:
            scale = eig[:p].clamp_min(self.eps * eig[0]).rsqrt()
        else:
            scale = torch.ones(p, dtype=torch.float64, device=x.device)
        self.mean, self.components, self.scale = mean, comps.contiguous(), scale
        self.explained_variance, self.explained_variance_ratio = eig[:p].clone(), ratio[:p].clone()
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Project features.

        Args:
            x: (N, D) features (D = the fitted dimension).

        Returns:
            (N, P) projections, dtype and device of ``x``.
        """
        self._check_fitted()
        if x.ndim != 2 or x.shape[1] != self.in_dim:
            raise ValueError(
                f"PCA was fitted on D={self.in_dim} features, got x of shape {tuple(x.shape)} "
                f"(D={x.shape[-1] if x.ndim else None})"
            )
        kw = {"dtype": x.dtype, "device": x.device}
        proj = (x - self.mean.to(**kw)) @ self.components.to(**kw).T  # [N,D] @ [D,P] -> [N,P]
        return proj * self.scale.to(**kw) if self.whiten else proj

    def extra_repr(self) -> str:
        fitted = f"{self.in_dim} -> {self.out_dim}" if self.is_fitted else "unfitted"
        return (
            f"{fitted}, n_components={self.n_components}, "
            f"variance_fraction={self.variance_fraction}, whiten={self.whiten}"
        )

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise RuntimeError(
                "PCA is not fitted: call fit(reference_features) or load a state_dict"
            )

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        # Resize the (possibly empty) buffers to the saved shapes, so that an unfitted
        # PCA built from the same config accepts a fitted state_dict.
        for name in _BUFFERS:
            key = prefix + name
            if key in state_dict:
                src = state_dict[key]
                setattr(self, name, torch.empty_like(src, device=getattr(self, name).device))
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
