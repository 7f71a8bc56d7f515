"""Batches of anchor frames for :class:`~mspr_torch.training.module.HeadTrainer`.

Training batches are (A,) index tensors into the training frames: each step
evaluates the LMNN terms of A anchors against all training frames (or their
impostor candidates, see :mod:`mspr_torch.heads.neighbours`), so an epoch makes several
optimizer steps. Validation has one dummy batch: the module evaluates
all held-out frames at once.
"""

from __future__ import annotations

import lightning as L
import torch
from torch.utils.data import DataLoader, Sampler, TensorDataset


class EpochShuffleSampler(Sampler[int]):
    """A permutation drawn from ``seed + epoch``: a resumed run sees the same order.

    Lightning calls :meth:`set_epoch` before every epoch.
    """

    def __init__(self, n: int, seed: int = 0) -> None:
        self.n = n
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed + self.epoch)
        return iter(torch.randperm(self.n, generator=g).tolist())

    def __len__(self) -> int:
        return self.n


class AnchorDataModule(L.LightningDataModule):
    """Shuffled mini-batches of anchor indices.

    Args:
        n_anchors: number of training frames N.
        batch_size: anchors per step; None for the full batch (one step per epoch).
        seed: seed of the shuffling generator.
    """

    def __init__(self, n_anchors: int, batch_size: int | None = 256, seed: int = 0) -> None:
        super().__init__()
        if n_anchors < 1:
            raise ValueError(f"n_anchors must be >= 1, got {n_anchors}")
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {batch_size}")
        self.n_anchors = n_anchors
        self.batch_size = n_anchors if batch_size is None else min(batch_size, n_anchors)
        self.seed = seed

    def train_dataloader(self) -> DataLoader:
        return DataLoader(
            TensorDataset(torch.arange(self.n_anchors)),
            batch_size=self.batch_size,
            sampler=EpochShuffleSampler(self.n_anchors, self.seed),
        )

    def val_dataloader(self) -> DataLoader:
        return DataLoader(TensorDataset(torch.zeros(1)), batch_size=1)
