"""Per-block PCA with [0, 1] scaling, fitted on the reference: (N, D) -> (N, blocks * P).

HOUP (Fazl-Ersi & Tsotsos, IJRR 2012) reduces the histogram of every block by its own
PCA (70 components, over 95 % of the variance in the paper) and scales every value
to [0, 1] on the training data before the SVM, which the paper credits with 10 to 15
points of accuracy. :class:`BlockPCA` does both, fitted on the reference traverse
like the run's :class:`~mspr_torch.features.pca.PCA`, whose place it takes in
``conf/features/houp.yaml``.

Per-block projections followed by a per-component affine scaling are one affine
map, so the fitted map is stored in :class:`PCA`'s own buffers: ``components`` is the
block-diagonal basis with each row multiplied by its scale factor, and ``mean`` is
shifted so that each component's reference minimum maps to 0. A ``BlockPCA``
state_dict therefore loads into a plain ``PCA()`` and gives the same output, which
is how run checkpoints rebuild it (``mspr_torch.pipeline.checkpoints.pca_from_state``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mspr_torch.features.pca import PCA


class BlockPCA(PCA):
    """One PCA per contiguous block of features, then scaling to [0, 1].

    Feature j belongs to block ``j // (D / n_blocks)`` (HOUP's block-major layout).
    Each block keeps the same number of components P; with ``scale_to_unit`` each
    output is ``(y - min) / (max - min)`` with min and max over the fitted (reference)
    rows, so the reference lies in [0, 1] and other frames close to it (not clipped).
    A component without range on the reference (a degenerate block) outputs 0.

    Args:
        blocks: number of blocks, or the (rows, cols) grid of the backbone.
        n_components: components P per block, or None to use ``variance_fraction``.
        variance_fraction: with ``n_components=None``, P is the fewest components that
            reach this fraction of the variance in every block.
        scale_to_unit: scale every output to [0, 1] on the fitted data.

    Buffers: those of :class:`PCA` (float64): ``mean`` (D,), ``components``
    (blocks * P, D) block-diagonal (rows scaled when ``scale_to_unit``; orthonormal
    otherwise), ``scale`` (blocks * P,) ones, ``explained_variance`` (blocks * P,)
    and ``explained_variance_ratio`` (blocks * P,), each ratio of its own block's
    variance, block by block.
    """

    def __init__(
        self,
        *,
        blocks: int | Sequence[int] = 9,
        n_components: int | None = 70,
        variance_fraction: float | None = None,
        scale_to_unit: bool = True,
    ) -> None:
        super().__init__(n_components=n_components, variance_fraction=variance_fraction)
        grid = [int(blocks)] if isinstance(blocks, int) else [int(v) for v in blocks]
        if not grid or min(grid) < 1:
            raise ValueError(f"blocks must be a positive int or a (rows, cols) grid, got {blocks}")
        n_blocks = 1
        for v in grid:
            n_blocks *= v
        self.n_blocks = n_blocks
        self.scale_to_unit = bool(scale_to_unit)

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> BlockPCA:
        """Fit every block's PCA and the [0, 1] scaling on the reference features.

        Args:
            x: (N, D) features, D a multiple of the number of blocks.

        Returns:
            self, fitted (buffers on ``x``'s device).

        Raises:
            ValueError: ``x`` is not (N, D) with D divisible by the blocks; holds NaN or
                inf; ``n_components`` is not below N (centring leaves N - 1 directions)
                or exceeds the block size.
        """
        if x.ndim != 2 or x.shape[1] % self.n_blocks:
            raise ValueError(
                f"x must be (N, D) with D a multiple of blocks={self.n_blocks}, got {tuple(x.shape)}"
            )
        n, d = x.shape
        block_dim = d // self.n_blocks
        if self.n_components is not None and self.n_components >= n:
            raise ValueError(
                f"n_components={self.n_components} per block needs more reference frames than "
                f"components (centred data has N - 1 directions), got N={n} frames; use "
                f"features.pca.n_components={max(1, n - 1)} or fewer, or a longer reference"
            )
        if self.n_components is not None and self.n_components > block_dim:
            raise ValueError(
                f"n_components={self.n_components} per block exceeds the block size {block_dim}"
            )
        bad = ~torch.isfinite(x)
        if bad.any():
            row, col = (int(v) for v in bad.nonzero()[0])
            raise ValueError(
                f"x contains NaN or inf: first at row (frame) {row}, column {col} "
                f"({float(x[row, col])}); BlockPCA needs finite features"
            )
        x64 = x.to(torch.float64)
        keep = {"n_components": self.n_components, "variance_fraction": 1.0}
        # [N,D] -> blocks x [N,D/blocks]
        fits = [_fit_block(i, part, keep) for i, part in enumerate(x64.split(block_dim, dim=1))]
        p = self.n_components or self._shared_count(fits)
        comps = torch.block_diag(*(f.components[:p] for f in fits))  # [blocks*P, D]
        mean = torch.cat([f.mean for f in fits])  # [D]
        if self.scale_to_unit:
            y = (x64 - mean) @ comps.T  # [N, blocks*P]
            low, span = y.min(dim=0).values, y.max(dim=0).values - y.min(dim=0).values
            flat = span <= 1e-12 * span.max().clamp_min(1e-300)
            factor = torch.where(flat, torch.zeros_like(span), 1.0 / span.clamp_min(1e-300))
            mean = mean + low @ comps  # (x - mean') C.T = (x - mean) C.T - low, as C C.T = I
            comps = comps * factor[:, None]
        self.mean, self.components = mean, comps.contiguous()
        self.scale = torch.ones(comps.shape[0], dtype=torch.float64, device=x.device)
        self.explained_variance = torch.cat([f.explained_variance[:p] for f in fits])
        self.explained_variance_ratio = torch.cat([f.explained_variance_ratio[:p] for f in fits])
        return self

    def _shared_count(self, fits: list[PCA]) -> int:
        """Fewest components reaching ``variance_fraction`` in every block."""
        counts = []
        for f in fits:
            cum = torch.cumsum(f.explained_variance_ratio, dim=0)
            target = cum.new_tensor(self.variance_fraction - 1e-12)
            counts.append(int(torch.searchsorted(cum, target)) + 1)
        return min(max(counts), *(f.components.shape[0] for f in fits))

    def extra_repr(self) -> str:
        fitted = f"{self.in_dim} -> {self.out_dim}" if self.is_fitted else "unfitted"
        return (
            f"{fitted}, blocks={self.n_blocks}, n_components={self.n_components}, "
            f"variance_fraction={self.variance_fraction}, scale_to_unit={self.scale_to_unit}"
        )


def _fit_block(index: int, part: torch.Tensor, keep: dict) -> PCA:
    """The PCA of one block, with the block named when it cannot be fitted."""
    try:
        return PCA(**keep).fit(part)
    except ValueError as err:
        raise ValueError(f"block {index}: {err}") from None
