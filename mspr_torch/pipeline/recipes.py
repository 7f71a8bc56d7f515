"""The recipes behind ``train.py`` and ``eval.py``; no maths here.

load route pair -> extract (cached) features -> fit PCA on the reference -> build
tilings and train the heads -> match the query traverse with every method -> evaluate
every method -> export metrics, curves, plots, checkpoint.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from mspr_torch.data.route import RoutePair
from mspr_torch.pipeline.checkpoints import (
    checkpoint_file,
    merge_saved_config,
    method_states,
    pca_from_state,
    publish_checkpoint,
    run_state,
    store_method_states,
)
from mspr_torch.pipeline.stages import (
    compare_methods,
    compute_features,
    objective,
    resolve_device,
    run_info,
    stream_state,
    tilings_for,
    trainer_kwargs,
    training_views,
)
from mspr_torch.files import exclusive_dir_lock, remove_leftover_temp_files
from mspr_torch.matmul import set_cpu_matmul
from mspr_torch.report import export_run
from mspr_torch.training import load_head_checkpoint, train_heads

log = logging.getLogger(__name__)


def train(cfg: DictConfig) -> float:
    """Train heads on the reference traverse, evaluate every method, export the run.

    Returns:
        The multi-scale method's recall at 100 % precision (the sweep objective).
    """
    out = Path(cfg.paths.output_dir)
    # One run per output directory: a second one refuses before it reads or writes anything.
    with exclusive_dir_lock(out, what="run"):
        _sweep_leftovers(out)
        return _train(cfg, out)


def _sweep_leftovers(out: Path) -> None:
    """Remove the temporary files killed runs left in the run's own folders (lock held).

    Not recursive: a cache_dir inside the output dir may hold another run's live temp file.
    """
    for folder in (out, out / "heads", out / "heads" / "checkpoints", out / "plots"):
        for path in remove_leftover_temp_files(folder, recursive=False):
            log.info("removed %s, left by a killed run", path)


def _train(cfg: DictConfig, out: Path) -> float:
    device = resolve_device(cfg.device)
    set_cpu_matmul(str(cfg.get("cpu_matmul", "auto")))
    torch.manual_seed(int(cfg.seed))
    pair: RoutePair = instantiate(cfg.dataset)
    log.info("loaded %s: %d reference, %d query frames", pair.name, len(pair.reference), len(pair.query))

    init = init_path = None
    if cfg.get("init_from"):
        init_path = checkpoint_file(cfg.init_from)
        init = load_head_checkpoint(init_path, map_location="cpu")
        log.info("fine-tuning from %s", init_path)
    init_pca = None
    if init is not None and not cfg.get("refit_pca"):
        init_pca = pca_from_state(run_state(init.extra_state, init_path, "pca"))
    feats = compute_features(cfg, pair, device, pca=init_pca)
    if init is not None and init.bank.in_dim != feats.pca.out_dim:
        raise ValueError(
            f"{init_path}: init_from heads take {init.bank.in_dim}-d features but the refitted PCA "
            f"gives {feats.pca.out_dim}-d; set features.pca.n_components={init.bank.in_dim}"
        )

    scales = instantiate(cfg.scales.scales)
    tilings = tilings_for(cfg, scales, pair)
    settings = instantiate(cfg.heads)
    views = training_views(cfg, pair, feats, settings, device)
    bank = train_heads(
        feats.reference.to(device),
        tilings,
        settings,
        views=None if views is None else views.to(device),
        output_dir=out / "heads",
        trainer=trainer_kwargs(cfg, device),
        seed=int(cfg.seed),
        init_state=None if init is None else init.bank,
        extra_state={
            "pca": {k: v.cpu() for k, v in feats.pca.state_dict().items()},
            "config": OmegaConf.to_container(cfg, resolve=False),
            "backbone_dim": feats.backbone_dim,
            # what mspr_torch.online.Localiser needs besides the heads
            "stream": stream_state(pair, feats),
        },
    )
    publish_checkpoint(out)
    # methods that train on the reference (SVM arrays) reuse what init_from trained on the same
    trained = method_states(init.extra_state) if init is not None else {}
    scored = compare_methods(cfg, pair, feats, bank, device, trained=trained)
    store_method_states(out, trained)
    export_run(instantiate(cfg.eval), out, pair, scored, run_info(cfg, pair))
    return objective(cfg, scored)


def evaluate(cfg: DictConfig) -> float:
    """Evaluate a saved run on ``cfg.dataset`` without training.

    Features, scales and heads come from the checkpoint; overriding ``features`` or
    ``scales`` on the command line with different ones fails with both named.
    """
    ckpt_path = checkpoint_file(cfg.checkpoint)
    ckpt = load_head_checkpoint(ckpt_path, map_location="cpu")
    saved = OmegaConf.create(run_state(ckpt.extra_state, ckpt_path, "config"))
    cfg = merge_saved_config(cfg, saved, ckpt_path)
    out = Path(cfg.paths.output_dir)
    with exclusive_dir_lock(out, what="evaluation"):
        _sweep_leftovers(out)
        return _evaluate(cfg, out, ckpt_path, ckpt)


def _evaluate(cfg: DictConfig, out: Path, ckpt_path: Path, ckpt) -> float:
    device = resolve_device(cfg.device)
    set_cpu_matmul(str(cfg.get("cpu_matmul", "auto")))
    torch.manual_seed(int(cfg.seed))
    pair: RoutePair = instantiate(cfg.dataset)
    pca = pca_from_state(run_state(ckpt.extra_state, ckpt_path, "pca"))
    feats = compute_features(cfg, pair, device, pca=pca)
    if ckpt.bank.in_dim != feats.pca.out_dim:
        raise ValueError(
            f"{ckpt_path}: heads take {ckpt.bank.in_dim}-d features, PCA gives {feats.pca.out_dim}-d"
        )
    scored = compare_methods(cfg, pair, feats, ckpt.bank, device, trained=method_states(ckpt.extra_state))
    export_run(instantiate(cfg.eval), out, pair, scored, run_info(cfg, pair))
    return objective(cfg, scored)
