"""Training of the metric heads: the recipe, the LightningModule and the pipeline stage."""

from mspr_torch.training.datamodule import AnchorDataModule
from mspr_torch.training.module import HeadTrainer, knn_accuracy, split_reference
from mspr_torch.training.refresh import RefreshSchedule
from mspr_torch.training.settings import HeadTraining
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
    "HeadTraining",
    "RefreshSchedule",
    "knn_accuracy",
    "load_head_bank",
    "load_head_checkpoint",
    "split_reference",
    "train_heads",
]
