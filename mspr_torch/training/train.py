"""Train all heads on a reference traverse; resume, fine-tune, reload.

:func:`train_heads` is the stage the pipeline calls: reference features and
tilings in, a trained :class:`HeadBank` out, with Lightning doing the loop
(early stopping on held-out place-field accuracy, best and last checkpoints,
CSV/TensorBoard logs) under ``output_dir``. Like the other pipeline stages it
skips work already done: a finished run with the same inputs is reloaded, a
killed one resumes from ``checkpoints/last.ckpt``.

Layout of ``output_dir``::

    checkpoints/best-epoch=NNN.ckpt   best val/knn_acc
    checkpoints/last.ckpt             end of the latest epoch (resume point)
    logs/version_*/metrics.csv        CSV logger (and TensorBoard events when installed)
    heads_done.json                   written when training finished

Lightning ``Trainer`` settings: the pipeline passes ``conf/trainer/default.yaml``.
Called without them (e.g. from a notebook), the Trainer runs with Lightning's own
defaults plus :data:`TRAINER_BASE`, the settings this training relies on.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger

from mspr_torch.files import atomic_write_bytes, atomic_write_json
from mspr_torch.heads.bank import HeadBank
from mspr_torch.heads.mahalanobis import shrink_toward_euclidean
from mspr_torch.scales import Scale, Tiling
from mspr_torch.training.datamodule import AnchorDataModule
from mspr_torch.training.module import CHECKPOINT_FORMAT, HeadTrainer
from mspr_torch.training.settings import HeadTraining

log = logging.getLogger(__name__)

MONITOR = "val/knn_acc"

#: Trainer settings the head training relies on, under any ``trainer=`` given: one
#: device (every step embeds all training frames in one process) and deterministic
#: kernels (a resumed run equals an uninterrupted one). ``trainer=`` may override them.
TRAINER_BASE: Mapping[str, Any] = {"devices": 1, "deterministic": True}


@dataclass(frozen=True, eq=False)
class HeadCheckpoint:
    """A checkpoint of :func:`train_heads`, reloaded.

    Attributes:
        bank: the heads, on CPU (or ``map_location``), in eval mode.
        tilings: the H tilings the heads were trained on (labels (R,) long).
        extra_state: the free dict saved with the heads (e.g. the pipeline's PCA state).
        epoch: epoch at which the checkpoint was written.
        global_step: optimizer steps done.
        hparams: the trainer's hyperparameters, the loss settings (``"loss"``) and the
            refresh schedule (``"refresh"``, empty for checkpoints written before it was stored).
        shrinkage: (H,) each head's shrinkage toward the Euclidean metric chosen on the
            held-out queries (1: as trained), already applied to ``bank``.
    """

    bank: HeadBank
    tilings: list[Tiling]
    extra_state: dict[str, Any]
    epoch: int
    global_step: int
    hparams: dict[str, Any]
    shrinkage: torch.Tensor | None = None


def load_head_checkpoint(
    path: str | Path, expected_in_dim: int | None = None, map_location: str | torch.device = "cpu"
) -> HeadCheckpoint:
    """Rebuild the heads (and their tilings) from a checkpoint of :func:`train_heads`.

    Args:
        path: a ``.ckpt`` file.
        expected_in_dim: feature size the caller will feed (P); a mismatch raises a
            ValueError naming both sizes.
        map_location: where to load the tensors.

    Returns:
        The :class:`HeadCheckpoint`.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no head checkpoint at {path}")
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    meta = ckpt.get("mspr_heads")
    if meta is None:
        raise ValueError(f"{path} has no 'mspr_heads' block: not a head checkpoint")
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: head checkpoint format {meta.get('format')}, expected {CHECKPOINT_FORMAT}")
    if expected_in_dim is not None and meta["in_dim"] != expected_in_dim:
        raise ValueError(
            f"{path}: heads were trained on {meta['in_dim']}-d features, "
            f"but the current features are {expected_in_dim}-d"
        )
    scales = [Scale(size=s["size"], offsets=s["offsets"]) for s in meta["scales"]]
    bank = HeadBank(scales, in_dim=meta["in_dim"], out_dim=meta["out_dim"])
    L = ckpt["state_dict"]["bank.L"]
    alpha = ckpt["state_dict"].get("shrink_alpha")
    if alpha is not None and bool((alpha != 1).any()):
        L = shrink_toward_euclidean(L, alpha)  # the heads as validation chose them
    bank.load_heads({"L": L})
    bank = bank.to(map_location).eval()
    by_size = {s.size: s for s in scales}
    tilings = []
    for t, labels in zip(meta["tilings"], meta["labels"]):
        tilings.append(Tiling(scale=by_size[t["size"]], m=t["m"], offset=t["offset"], labels=labels.cpu(),
                              n_fields=t["n_fields"], unit=meta["unit"]))
    return HeadCheckpoint(
        bank=bank,
        tilings=tilings,
        extra_state=dict(meta.get("extra_state") or {}),
        epoch=int(ckpt.get("epoch", -1)),
        global_step=int(ckpt.get("global_step", -1)),
        hparams={**dict(ckpt.get("hyper_parameters", {})), "loss": meta.get("loss", {}),
                 "refresh": meta.get("refresh", {})},
        shrinkage=None if alpha is None else alpha.cpu(),
    )


def load_head_bank(
    path: str | Path, expected_in_dim: int | None = None, map_location: str | torch.device = "cpu"
) -> HeadBank:
    """The :class:`HeadBank` of a checkpoint (see :func:`load_head_checkpoint`)."""
    return load_head_checkpoint(path, expected_in_dim, map_location).bank


def _scales_of(tilings: Sequence[Tiling]) -> list[Scale]:
    scales: list[Scale] = []
    for t in tilings:
        if not scales or scales[-1] != t.scale:
            scales.append(t.scale)
    return scales


def _fingerprint(features: torch.Tensor, tilings: Sequence[Tiling], settings: dict) -> str:
    h = hashlib.sha256()
    f = features.detach().cpu().contiguous()
    h.update(f"{tuple(f.shape)}{f.dtype}".encode())
    h.update(f.numpy().tobytes())
    for t in tilings:
        h.update(t.key.encode())
        h.update(t.labels.cpu().numpy().tobytes())
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return h.hexdigest()


def train_heads(
    ref_features: torch.Tensor,
    tilings: Sequence[Tiling],
    settings: HeadTraining | None = None,
    *,
    output_dir: str | Path,
    trainer: Mapping[str, Any] | None = None,
    seed: int = 0,
    init_state: HeadBank | Mapping[str, torch.Tensor] | None = None,
    extra_state: dict[str, Any] | None = None,
    resume: bool = True,
    views: torch.Tensor | None = None,
) -> HeadBank:
    """Train one LMNN Mahalanobis head per tiling, all together, and return the best.

    Args:
        ref_features: (R, P) reference features (after PCA).
        tilings: the H tilings from :func:`mspr_torch.scales.build_tilings` (labels (R,)).
        settings: head size, loss, refresh schedule, optimizer, batch size, held-out
            split and early stopping; None for ``HeadTraining()`` (its defaults).
        output_dir: folder for checkpoints, logs and the completion marker.
        trainer: Lightning ``Trainer`` keyword arguments (accelerator, max_epochs,
            precision, ...) on top of :data:`TRAINER_BASE`; anything not given is
            Lightning's default. Callbacks, loggers and ``default_root_dir`` are added here.
        seed: seeds everything (``seed_everything``) and the anchor shuffling.
        init_state: heads to start from (fine-tuning), a HeadBank or its state dict with
            the same keys and shapes; None for the Euclidean start.
        extra_state: dict stored in every checkpoint (e.g. PCA state); see
            :func:`load_head_checkpoint`.
        resume: reuse ``output_dir``: return a finished run with the same inputs, or
            continue a killed one from ``checkpoints/last.ckpt``. False trains afresh.
        views: (V, R, P) the reference frames under V other conditions (augmented
            renderings, or other traverses of the route aligned frame by frame), in the
            same feature space; None: the reference only. Never the query traverse.

    Returns:
        The bank of the best checkpoint (highest held-out accuracy), in eval mode, on
        the device of ``ref_features``.
    """
    tilings = list(tilings)
    if ref_features.ndim != 2:
        raise ValueError(f"ref_features must be (R, P), got {tuple(ref_features.shape)}")
    if not tilings:
        raise ValueError("tilings must not be empty")
    settings = HeadTraining() if settings is None else settings
    trainer_kwargs = {**TRAINER_BASE, **dict(trainer or {})}
    output_dir = Path(output_dir)
    ckpt_dir = output_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    done_path = output_dir / "heads_done.json"
    in_dim = ref_features.shape[1]

    if views is not None and (views.ndim != 3 or tuple(views.shape[1:]) != tuple(ref_features.shape)):
        raise ValueError(
            f"views must be (V, R, P) = (V, {ref_features.shape[0]}, {in_dim}) like the reference "
            f"features, got {tuple(views.shape)}"
        )
    fingerprint = _fingerprint(ref_features, tilings, {
        **settings.describe(), "seed": seed,
        "init_state": None if init_state is None else _state_digest(init_state),
        "views": None if views is None else _tensor_digest(views),
    })

    if resume and done_path.is_file():
        done = json.loads(done_path.read_text())
        best = Path(done.get("best", ""))
        finished = done.get("early_stopped") or (done.get("max_epochs") or 0) >= (
            trainer_kwargs.get("max_epochs") or 0
        )
        if done.get("fingerprint") == fingerprint and best.is_file() and finished:
            log.info("heads already trained in %s, loading %s", output_dir, best.name)
            return load_head_bank(best, in_dim, map_location=ref_features.device)

    L.seed_everything(seed, workers=True, verbose=False)
    bank = HeadBank(_scales_of(tilings), in_dim=in_dim, out_dim=settings.out_dim)
    if init_state is not None:
        bank.load_heads(init_state)
    module = HeadTrainer(
        bank, settings.loss, ref_features, tilings, refresh=settings.refresh,
        optimizer=settings.optimizer, val_every=settings.val_every, val_knn_k=settings.val_knn_k,
        extra_state=extra_state, fingerprint=fingerprint,
        views=views if settings.learn else None, shrinkage=settings.shrinkage,
        shrinkage_by=settings.shrinkage_by, anchor_views=settings.anchor_views,
    )
    if not settings.learn:
        return _write_untrained(module, ckpt_dir, done_path, fingerprint, ref_features.device)
    data = AnchorDataModule(module.n_anchors, batch_size=settings.batch_size, seed=seed)
    checkpoint = ModelCheckpoint(
        dirpath=ckpt_dir, filename="best-{epoch:03d}", monitor=MONITOR, mode="max",
        save_top_k=1, auto_insert_metric_name=False,
    )
    # The resume point, rewritten after every epoch. (Lightning's save_last only
    # writes when the monitored checkpoint improved.)
    last_checkpoint = ModelCheckpoint(
        dirpath=ckpt_dir, filename="last", monitor=None, save_top_k=1, every_n_epochs=1,
        enable_version_counter=False,
    )
    stopper = EarlyStopping(monitor=MONITOR, mode="max", patience=settings.patience,
                            min_delta=settings.min_delta)
    loggers: list = [CSVLogger(output_dir, name="logs")]
    try:
        from lightning.pytorch.loggers import TensorBoardLogger
        import tensorboard  # noqa: F401

        loggers.append(TensorBoardLogger(output_dir, name="logs", version=loggers[0].version))
    except ImportError:
        pass
    pl_trainer = L.Trainer(
        **trainer_kwargs,
        default_root_dir=output_dir,
        callbacks=[checkpoint, last_checkpoint, stopper],
        logger=loggers,
    )
    last = ckpt_dir / "last.ckpt"
    ckpt_path = str(last) if resume and last.is_file() else None
    if ckpt_path:
        log.info("resuming head training from %s", last)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*does not have many workers.*")
        warnings.filterwarnings("ignore", ".*exists and is not empty.*")
        pl_trainer.fit(module, datamodule=data, ckpt_path=ckpt_path)

    best = checkpoint.best_model_path or str(last)
    atomic_write_json(done_path, {
        "best": str(Path(best).resolve()),
        "best_score": None if checkpoint.best_model_score is None else float(checkpoint.best_model_score),
        "epochs": pl_trainer.current_epoch,
        "max_epochs": trainer_kwargs.get("max_epochs"),
        "early_stopped": stopper.stopped_epoch > 0,
        "global_step": pl_trainer.global_step,
        "fingerprint": fingerprint,
    })
    return load_head_bank(best, in_dim, map_location=ref_features.device)


def _write_untrained(module: HeadTrainer, ckpt_dir: Path, done_path: Path, fingerprint: str,
                     device: torch.device) -> HeadBank:
    """The checkpoint of heads that are not trained (``learn=False``): the start, as it is."""
    best = ckpt_dir / "best-epoch=000.ckpt"
    buf = io.BytesIO()
    torch.save({"state_dict": module.state_dict(), "mspr_heads": module.checkpoint_meta(),
                "epoch": 0, "global_step": 0, "hyper_parameters": dict(module.hparams)}, buf)
    atomic_write_bytes(best, buf.getvalue())
    atomic_write_json(done_path, {"best": str(best.resolve()), "best_score": None, "epochs": 0,
                                  "max_epochs": 0, "early_stopped": True, "global_step": 0,
                                  "fingerprint": fingerprint})
    log.info("heads not trained (learn=False): the Euclidean metric, in %s", best)
    return load_head_bank(best, module.bank.in_dim, map_location=device)


def _tensor_digest(x: torch.Tensor) -> str:
    t = x.detach().cpu().contiguous()
    return hashlib.sha256(f"{tuple(t.shape)}{t.dtype}".encode() + t.numpy().tobytes()).hexdigest()


def _state_digest(state: HeadBank | Mapping[str, torch.Tensor]) -> str:
    sd = state.state_dict() if isinstance(state, HeadBank) else state
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
