"""The recipe of head training, as one typed object (``conf/heads/lmnn.yaml`` builds it).

:class:`HeadTraining` holds everything :func:`~mspr_torch.training.train_heads` needs
besides the inputs and the Lightning ``Trainer`` settings: the head size, the loss,
the impostor-candidate refresh schedule, the optimizer, the batch size, the held-out
split and early stopping. Its defaults are the library's, for use without Hydra::

    train_heads(ref_features, tilings, HeadTraining(batch_size=None), output_dir="runs/heads")
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import torch

from mspr_torch.data.augment import ConditionAugment
from mspr_torch.heads.lmnn import LMNNLoss
from mspr_torch.training.refresh import RefreshSchedule

#: How validation picks each head's shrinkage from the grid (``heads.shrinkage_rule``,
#: ``heads.single_frame_rule``).
SHRINKAGE_RULES = ("best", "one_se")

#: ``params -> Optimizer``, e.g. a Hydra ``_partial_`` or a ``functools.partial``.
OptimizerFactory = Callable[[Iterable[torch.nn.Parameter]], torch.optim.Optimizer]

#: Adam with learning rate 1e-2.
DEFAULT_OPTIMIZER: OptimizerFactory = functools.partial(torch.optim.Adam, lr=1e-2)


@dataclass(frozen=True, eq=False)
class HeadTraining:
    """How the heads are trained: one LMNN Mahalanobis head per tiling, all together.

    Attributes:
        out_dim: E of every head; None for square heads (E = P), E < P for low-rank heads.
        loss: the objective and its impostor search (k=3, margin 1, mu 0.5, 64 candidates
            by default).
        refresh: how often the impostor candidates are searched again (every epoch by
            default); unused when ``loss.max_candidates`` is None (dense every step).
        optimizer: ``params -> Optimizer``; Adam with learning rate 1e-2 by default.
        batch_size: anchor frames per step (each against all training frames, or their
            impostor candidates); None for the full batch.
        val_every: every ``val_every``-th reference frame is held out for early stopping
            (5: frames 4, 9, 14, ..., i.e. 20 %), see :func:`~mspr_torch.training.split_reference`.
        val_knn_k: k of the held-out k-NN place-field accuracy (``val/knn_acc``).
        patience: epochs without improvement of ``val/knn_acc`` before stopping.
        min_delta: smallest accuracy gain counted as an improvement.
        learn: False: no training, every head is the Euclidean metric (``heads=none``).
        augment: renders every reference frame under ``augment.views`` random changes
            of condition; the heads then learn to match each view to the original
            frames of its place field, and validation asks the held-out frames' views
            to find their field (see :mod:`mspr_torch.training.module`). None: the
            reference frames only (the papers' setting).
        shrinkage: grid of alpha in [0, 1]: at each validation every head is also tried
            shrunk toward the Euclidean metric, (1 - alpha) s I + alpha L, and keeps the
            best alpha (ties: the smallest). None: the heads as trained (alpha 1).
        shrinkage_by: which heads share one alpha: ``"head"``, ``"scale"`` (the offsets of
            a scale, on their mean accuracy) or ``"all"``.
        shrinkage_rule: ``"best"`` (the alpha of the best held-out accuracy) or ``"one_se"``
            (the smallest alpha within one binomial standard error of the best: the metric
            nearest Euclidean that validation cannot tell from the best).
        single_frame_rule: the same choice for single-frame matching on a learned head
            (``nearest_neighbour_learned``); ``"one_se"`` by default.
        anchor_views: with views, the anchor frames: ``"all"`` (the reference's and the
            views') or ``"other"`` (the views' only: the loss is then the query's task).
        use_training_traverses: train on the pair's training traverses
            (``dataset.train_traverses``) as views; False: the reference alone (the papers).
    """

    out_dim: int | None = None
    loss: LMNNLoss = field(default_factory=LMNNLoss)
    refresh: RefreshSchedule = field(default_factory=RefreshSchedule)
    optimizer: OptimizerFactory = DEFAULT_OPTIMIZER
    batch_size: int | None = 256
    val_every: int = 5
    val_knn_k: int = 1
    patience: int = 5
    min_delta: float = 0.0
    learn: bool = True
    augment: ConditionAugment | None = None
    shrinkage: tuple[float, ...] | None = None
    shrinkage_by: str = "head"
    shrinkage_rule: str = "best"
    single_frame_rule: str = "one_se"
    anchor_views: str = "all"
    use_training_traverses: bool = True

    def __post_init__(self) -> None:
        if self.shrinkage is not None:
            object.__setattr__(self, "shrinkage", tuple(float(a) for a in self.shrinkage))
            if not self.shrinkage or any(not 0.0 <= a <= 1.0 for a in self.shrinkage):
                raise ValueError(f"shrinkage must be a non-empty list of values in [0, 1], got {list(self.shrinkage)}")
        if self.shrinkage_by not in ("head", "scale", "all"):
            raise ValueError(f"shrinkage_by must be 'head', 'scale' or 'all', got {self.shrinkage_by!r}")
        for name in ("shrinkage_rule", "single_frame_rule"):
            if getattr(self, name) not in SHRINKAGE_RULES:
                raise ValueError(f"{name} must be one of {SHRINKAGE_RULES}, got {getattr(self, name)!r}")
        if self.anchor_views not in ("all", "other"):
            raise ValueError(f"anchor_views must be 'all' or 'other', got {self.anchor_views!r}")
        if self.augment is not None and not isinstance(self.augment, ConditionAugment):
            raise ValueError(f"augment must be a ConditionAugment or None, got {type(self.augment).__name__}")
        if self.out_dim is not None and self.out_dim < 1:
            raise ValueError(f"out_dim must be >= 1 or None, got {self.out_dim}")
        if not isinstance(self.loss, LMNNLoss):
            raise ValueError(f"loss must be an LMNNLoss, got {type(self.loss).__name__}")
        if not isinstance(self.refresh, RefreshSchedule):
            raise ValueError(f"refresh must be a RefreshSchedule, got {type(self.refresh).__name__}")
        if not callable(self.optimizer):
            raise ValueError(f"optimizer must be callable (params -> Optimizer), got {self.optimizer!r}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {self.batch_size}")
        if self.val_every < 2:
            raise ValueError(f"val_every must be >= 2 (1 frame in val_every held out), got {self.val_every}")
        if self.val_knn_k < 1:
            raise ValueError(f"val_knn_k must be >= 1, got {self.val_knn_k}")
        if self.patience < 0:
            raise ValueError(f"patience must be >= 0 (epochs), got {self.patience}")
        if self.min_delta < 0:
            raise ValueError(f"min_delta must be >= 0, got {self.min_delta}")

    def describe(self) -> dict[str, Any]:
        """The settings as JSON-ready values with no memory addresses (a run's identity)."""
        return {
            "out_dim": self.out_dim,
            "loss": repr(self.loss),
            "refresh": repr(self.refresh),
            "optimizer": _callable_repr(self.optimizer),
            "batch_size": self.batch_size,
            "val_every": self.val_every,
            "val_knn_k": self.val_knn_k,
            "patience": self.patience,
            "min_delta": self.min_delta,
            "learn": self.learn,
            "augment": None if self.augment is None else self.augment.config(),
            "shrinkage": None if self.shrinkage is None else list(self.shrinkage),
            "shrinkage_by": self.shrinkage_by,
            "shrinkage_rule": self.shrinkage_rule,
            "single_frame_rule": self.single_frame_rule,
            "anchor_views": self.anchor_views,
            "use_training_traverses": self.use_training_traverses,
        }


def _callable_repr(fn: Any) -> str:
    """Stable description of an optimizer factory (no memory addresses)."""
    if isinstance(fn, functools.partial):
        return f"partial({_callable_repr(fn.func)}, {fn.args!r}, {sorted(fn.keywords.items())!r})"
    return f"{getattr(fn, '__module__', '')}.{getattr(fn, '__qualname__', type(fn).__name__)}"
