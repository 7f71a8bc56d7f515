"""All Mahalanobis heads of all scales and offsets, as one batched parameter.

Chen et al. (2016, §3.3) learn one metric per (scale, offset) tiling. The
:class:`HeadBank` stores their matrices as one (H, E, P) parameter so that the
embeddings and the LMNN loss of all heads are computed together with batched
matrix products. Heads are ordered scale by scale (smallest first), offsets in
order, and keyed ``"s{size:g}_o{m}"`` exactly like
:class:`mspr_torch.scales.Tiling`.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import torch
from torch import nn

from mspr_torch.heads.mahalanobis import MahalanobisHead, identity_init
from mspr_torch.scales import Scale


class HeadBank(nn.Module):
    """H = sum of offsets Mahalanobis heads sharing one (H, E, P) parameter.

    Args:
        scales: the scales (strictly increasing sizes); each contributes ``offsets`` heads.
        in_dim: P, feature dimension.
        out_dim: E; None for square heads (E = P), E < P for low-rank heads.

    Attributes:
        L: (H, E, P) parameter; every slice starts at :func:`identity_init`
            (Euclidean distance).
        keys: the H head keys in order, e.g. ``["s6_o1", ..., "s96_o4"]``.
        scales: the scales, as given.
    """

    def __init__(self, scales: Sequence[Scale], in_dim: int, out_dim: int | None = None) -> None:
        super().__init__()
        scales = list(scales)
        if not scales:
            raise ValueError("scales must contain at least one Scale")
        sizes = [s.size for s in scales]
        if any(b <= a for a, b in zip(sizes, sizes[1:])):
            raise ValueError(f"scale sizes must be strictly increasing, got {sizes}")
        if in_dim < 1:
            raise ValueError(f"in_dim must be >= 1, got {in_dim}")
        out_dim = in_dim if out_dim is None else int(out_dim)
        if not 1 <= out_dim <= in_dim:
            raise ValueError(f"out_dim must be in 1..in_dim={in_dim}, got {out_dim}")
        self.scales = scales
        self.in_dim = int(in_dim)
        self.out_dim = out_dim
        self.keys: list[str] = [k for s in scales for k in s.keys]
        self._index = {k: i for i, k in enumerate(self.keys)}
        self._slices: dict[float, slice] = {}
        start = 0
        for s in scales:
            self._slices[s.size] = slice(start, start + s.offsets)
            start += s.offsets
        init = identity_init(out_dim, in_dim).expand(len(self.keys), -1, -1).clone()
        self.L = nn.Parameter(init)  # (H, E, P)
        # (H, E, P) the heads as single-frame matching uses them, when validation chose them
        # apart (see set_single_frame_heads); not in the state dict: a checkpoint keeps the choice
        self.register_buffer("single_frame_L", None, persistent=False)

    @property
    def n_heads(self) -> int:
        """H."""
        return len(self.keys)

    def index(self, key: str) -> int:
        """Position of head ``key`` along the first axis of L."""
        try:
            return self._index[key]
        except KeyError:
            raise KeyError(f"no head {key!r}; heads are {self.keys}") from None

    def head(self, key: str) -> MahalanobisHead:
        """A standalone :class:`MahalanobisHead` holding a *copy* of head ``key``'s L."""
        return MahalanobisHead.from_matrix(self.L[self.index(key)])

    def scale_slices(self) -> dict[float, slice]:
        """For each scale size, the slice of its M offset heads (offset order) along H."""
        return dict(self._slices)

    def _check_x(self, x: torch.Tensor) -> None:
        if x.ndim != 2 or x.shape[1] != self.in_dim:
            raise ValueError(f"x must be (N, {self.in_dim}), got {tuple(x.shape)}")

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        """Args: x: (N, P) features.  Returns: (H, N, E) embeddings of every head."""
        self._check_x(x)
        return torch.einsum("np,hep->hne", x, self.L.to(x.dtype))  # (H, N, E)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`embed`."""
        return self.embed(x)

    def embed_scale(self, x: torch.Tensor, size: float) -> torch.Tensor:
        """Args: x: (N, P) features; size: a scale size.  Returns: (M, N, E), offsets in order."""
        self._check_x(x)
        if size not in self._slices:
            raise KeyError(f"no scale of size {size!r}; sizes are {list(self._slices)}")
        L = self.L[self._slices[size]].to(x.dtype)  # (M, E, P)
        return torch.einsum("np,mep->mne", x, L)

    def embed_head(self, x: torch.Tensor, key: str) -> torch.Tensor:
        """Args: x: (N, P).  Returns: (N, E) embeddings of head ``key``."""
        self._check_x(x)
        return x @ self.L[self.index(key)].to(x.dtype).T

    def embed_head_single_frame(self, x: torch.Tensor, key: str) -> torch.Tensor:
        """Like :meth:`embed_head`, with the head single-frame matching uses: validation may
        shrink it further toward Euclidean than the sequence heads (``heads.single_frame_rule``).

        Args: x: (N, P).  Returns: (N, E).
        """
        if self.single_frame_L is None:
            return self.embed_head(x, key)
        self._check_x(x)
        return x @ self.single_frame_L[self.index(key)].to(x.dtype).T

    def set_single_frame_heads(self, L: torch.Tensor | None) -> None:
        """Keep (H, E, P) ``L`` as the heads of single-frame matching (None: the heads themselves)."""
        if L is not None and tuple(L.shape) != tuple(self.L.shape):
            raise ValueError(f"single-frame heads must be {tuple(self.L.shape)}, got {tuple(L.shape)}")
        self.single_frame_L = None if L is None else L.detach().to(self.L.device, self.L.dtype).clone()

    def load_heads(self, state: "HeadBank | Mapping[str, torch.Tensor]") -> None:
        """Copy L from another bank or state dict with the same keys and shapes (fine-tuning)."""
        sd = state.state_dict() if isinstance(state, HeadBank) else state
        if "L" not in sd:
            raise ValueError(f"state has no 'L' entry, got keys {sorted(sd)}")
        L = sd["L"]
        if tuple(L.shape) != tuple(self.L.shape):
            raise ValueError(
                f"initial heads have shape (H, E, P) = {tuple(L.shape)}, this bank needs "
                f"{tuple(self.L.shape)} (feature size {L.shape[-1]} vs {self.in_dim})"
            )
        if isinstance(state, HeadBank) and state.keys != self.keys:
            raise ValueError(f"initial heads are {state.keys}, this bank has {self.keys}")
        with torch.no_grad():
            self.L.copy_(L.to(self.L.device, self.L.dtype))

    def extra_repr(self) -> str:
        return f"heads={self.n_heads}, in_dim={self.in_dim}, out_dim={self.out_dim}"
