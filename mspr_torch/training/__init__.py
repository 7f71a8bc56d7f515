"""Training of the metric heads: the LightningModule and the pipeline stage."""

from mspr_torch.training.datamodule import AnchorDataModule
from mspr_torch.training.module import HeadTrainer, knn_accuracy, split_reference
from mspr_torch.training.train import (
    HeadCheckpoint,
    load_head_bank,
    load_head_checkpoint,
    train_heads,
)

__all__ = [
    "AnchorDataModule",
    "HeadCheckpoint",
    "HeadTrainer",
    "knn_accuracy",
    "load_head_bank",
    "load_head_checkpoint",
    "split_reference",
    "train_heads",
]
