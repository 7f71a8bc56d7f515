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
    heads_done.json                   written when training finished (unreadable: ignored,
                                      the run resumes from last.ckpt)

Checkpoints are data: they are read with ``torch.load(weights_only=True)``, so one
holding any pickled object besides tensors and plain containers is refused, not run.

Lightning ``Trainer`` settings: the pipeline passes ``conf/trainer/default.yaml``.
Called without them (e.g. from a notebook), the Trainer runs with Lightning's own
defaults plus :data:`TRAINER_BASE`, the settings this training relies on.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import pickle
import re
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import lightning as L
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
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

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: naming the file, when it is not a head checkpoint (see
            :func:`read_checkpoint`; no ``mspr_heads`` block, another format) or its
            heads take other features than ``expected_in_dim``.
    """
    path = Path(path)
    ckpt = read_checkpoint(path, map_location)
    meta = _head_meta(ckpt, path)
    if expected_in_dim is not None and meta["in_dim"] != expected_in_dim:
        raise ValueError(
            f"{path}: heads were trained on {meta['in_dim']}-d features, "
            f"but the current features are {expected_in_dim}-d"
        )
    scales = [Scale(size=s["size"], offsets=s["offsets"]) for s in meta["scales"]]
    bank = HeadBank(scales, in_dim=meta["in_dim"], out_dim=meta["out_dim"])
    L = ckpt["state_dict"]["bank.L"]
    alpha = ckpt["state_dict"].get("shrink_alpha")
    single = ckpt["state_dict"].get("single_frame_alpha")  # None: a checkpoint from before it
    if single is not None and not torch.equal(single, torch.ones_like(single) if alpha is None else alpha):
        bank.set_single_frame_heads(shrink_toward_euclidean(L, single))  # else: the heads themselves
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


#: What a head checkpoint's ``mspr_heads`` block must hold to rebuild the heads.
_META_KEYS = ("format", "scales", "unit", "in_dim", "out_dim", "tilings", "labels")


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The dict of a checkpoint file, read as data: tensors and plain containers only.

    ``torch.load(weights_only=True)`` refuses any other pickled object without building
    it, so a checkpoint from elsewhere cannot run code here. Lightning's own checkpoints
    (optimizer, loops and callback states, hyperparameters) need nothing allow-listed.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: naming the file, when it is truncated or corrupt, not a torch
            checkpoint, holds objects other than tensors and plain containers, or is not
            a dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such file (expected a head checkpoint written by train_heads)"
        )
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises by the damage: Unpickling, Runtime, OS, EOF errors...
        intact = _intact_archive(path)
        if intact and not isinstance(err, pickle.UnpicklingError):
            raise  # a sound file failed for another reason (e.g. map_location): torch's error says it
        raise (_refused(path, err) if intact else _damaged(path, err)) from err
    if not isinstance(ckpt, dict):
        raise ValueError(
            f"{path}: not a head checkpoint: it holds a {type(ckpt).__name__}, "
            f"expected the dict train_heads writes"
        )
    return ckpt


def _intact_archive(path: Path) -> bool:
    """Whether ``path`` is a complete zip archive whose members all pass their CRC check."""
    try:
        with zipfile.ZipFile(path) as archive:
            return archive.testzip() is None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError):
        return False


def _refused(path: Path, err: Exception) -> ValueError:
    """A sound archive whose pickle the weights-only unpickler refused: it holds objects
    (classes, functions) that unpickling would build or call."""
    return ValueError(
        f"{path}: not a plain head checkpoint: it holds pickled objects other than tensors "
        f"and plain containers, refused without loading them ({_gist(err)})"
    )


def _damaged(path: Path, err: Exception) -> ValueError:
    """A file that is no complete torch archive: truncated, corrupt, or something else."""
    return ValueError(
        f"{path}: not a readable head checkpoint (truncated, corrupt or not a torch file; "
        f"expected the torch archive train_heads writes): {type(err).__name__}: {_gist(err)}"
    )


def _gist(err: Exception) -> str:
    """torch's reason in a few words, without its advice to load with ``weights_only=False``."""
    text = str(err)
    refused = re.search(r"GLOBAL ([\w.]+)", text)
    if refused:
        return f"GLOBAL {refused.group(1).rstrip('.')}"
    operand = re.search(r"Unsupported operand \S+", text)
    if operand:
        return operand.group(0)
    first = text.strip().split("\n")[0].split(". ")[0]
    return first or repr(err)


def _head_meta(ckpt: dict[str, Any], path: Path) -> dict[str, Any]:
    """The checked ``mspr_heads`` block of a loaded checkpoint (:meth:`HeadTrainer.checkpoint_meta`)."""
    meta = ckpt.get("mspr_heads")
    if not isinstance(meta, dict):
        raise ValueError(
            f"{path} has no 'mspr_heads' block: not a head checkpoint (expected one written by "
            f"train_heads; found keys {sorted(map(str, ckpt))})"
        )
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path}: head checkpoint format {meta.get('format')}, expected {CHECKPOINT_FORMAT}"
        )
    missing = [k for k in _META_KEYS if k not in meta]
    state = ckpt.get("state_dict")
    if not isinstance(state, dict) or "bank.L" not in state:
        missing.append("state_dict['bank.L']")
    if missing:
        raise ValueError(f"{path}: incomplete head checkpoint, missing {missing}")
    return meta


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

    done = _read_done(done_path) if resume else None
    if done is not None:
        best = Path(str(done.get("best") or ""))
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
        shrinkage_rule=settings.shrinkage_rule, single_frame_rule=settings.single_frame_rule,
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
        plugins=[AtomicCheckpointIO()],
        **trainer_kwargs,
        default_root_dir=output_dir,
        callbacks=[checkpoint, last_checkpoint, stopper],
        logger=loggers,
    )
    last = ckpt_dir / "last.ckpt"
    ckpt_path = _resume_point(last) if resume else None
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


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writer, through :func:`mspr_torch.files.atomic_write_bytes`.

    Lightning saves into a temp file and moves it, which is a copy (cut short by a kill)
    when the temp folder is on another file system, with no fsync; this writes a unique
    temp file beside the checkpoint, fsyncs it and renames it into place.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        if storage_options is not None:
            raise TypeError(f"AtomicCheckpointIO takes no storage_options, got {storage_options!r}")
        buf = io.BytesIO()
        torch.save(checkpoint, buf)
        atomic_write_bytes(path, buf.getvalue())


def _resume_point(last: Path) -> str | None:
    """``last.ckpt`` if it is a whole archive; a damaged one is set aside and training restarts."""
    if not last.is_file():
        return None
    if _intact_archive(last):
        return str(last)
    damaged = last.with_name(last.name + ".damaged")
    os.replace(last, damaged)
    log.warning("resume point %s is damaged (truncated or corrupt); moved it to %s and training "
                "starts again from the beginning", last, damaged.name)
    return None


def _read_done(path: Path) -> dict[str, Any] | None:
    """The completion marker ``heads_done.json``, or None when absent or unreadable.

    A marker cut short or garbled (a crash while writing it by hand, a full disk) only
    costs the shortcut: the run resumes from ``checkpoints/last.ckpt``, which Lightning
    finds finished or continues, and the marker is written again.
    """
    if not path.is_file():
        return None
    try:
        done = json.loads(path.read_text())
    except (OSError, ValueError) as err:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        log.warning("ignoring unreadable completion marker %s (%s); resuming from the checkpoints",
                    path, err)
        return None
    if not isinstance(done, dict):
        log.warning("ignoring completion marker %s: expected a JSON object, got %s; resuming from "
                    "the checkpoints", path, type(done).__name__)
        return None
    return done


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
