"""The recipe behind ``train.py`` and ``eval.py``; no maths here.

load route pair -> extract (cached) features -> fit PCA on the reference -> build
tilings and train the heads -> match the query traverse at every scale -> verify
coarse to fine -> evaluate every method -> export metrics, curves, plots, checkpoint.
"""

from __future__ import annotations

import json
import logging
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from mspr_torch.data.route import RoutePair
from mspr_torch.features.extract import extract_features
from mspr_torch.features.pca import PCA
from mspr_torch.eval.suite import RunEvaluation, evaluate_run
from mspr_torch.files import atomic_copy
from mspr_torch.methods import build_inputs, run_methods
from mspr_torch.paths import PROJECT_ROOT, data_root
from mspr_torch.report import export_run
from mspr_torch.scales import build_tilings
from mspr_torch.training import load_head_checkpoint, train_heads

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "heads.ckpt"

for _name, _fn in (
    ("mspr_data_root", lambda: str(data_root())),
    ("mspr_project_root", lambda: str(PROJECT_ROOT)),
):
    if not OmegaConf.has_resolver(_name):
        OmegaConf.register_new_resolver(_name, _fn)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; anything else as given (``cuda:1``)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} but CUDA is not available; use device=cpu or auto")
    return device


@dataclass(frozen=True)
class Features:
    """PCA features of both traverses.

    Attributes:
        reference: (R, P) float32. query: (Q, P) float32. pca: the fitted PCA.
        backbone_dim: D, the backbone's output size.
    """

    reference: torch.Tensor
    query: torch.Tensor
    pca: PCA
    backbone_dim: int


def compute_features(
    cfg: DictConfig, pair: RoutePair, device: torch.device, pca: PCA | None = None
) -> Features:
    """Backbone features of both traverses (cached on disk), then PCA.

    Args:
        cfg: the run config (``features``, ``paths.cache_dir``).
        pair: the route pair.
        device: where the backbone runs.
        pca: a fitted PCA to reuse (evaluation, fine-tuning); None fits one on the reference.
    """
    backbone = instantiate(cfg.features.backbone)
    cache_dir = cfg.paths.get("cache_dir")
    kwargs = {"batch_size": int(cfg.features.batch_size), "device": device, "cache_dir": cache_dir}
    ref_raw = extract_features(pair.reference, backbone, **kwargs)
    qry_raw = extract_features(pair.query, backbone, **kwargs)
    if pca is None:
        pca = instantiate(cfg.features.pca).fit(ref_raw.double())
    elif pca.in_dim != backbone.out_dim:
        raise ValueError(
            f"the checkpoint's PCA expects {pca.in_dim}-d backbone features but "
            f"features={cfg.features.name} gives {backbone.out_dim}-d features; use the "
            f"checkpoint's backbone or set refit_pca=true"
        )
    pca = pca.float()
    return Features(pca(ref_raw.float()), pca(qry_raw.float()), pca, backbone.out_dim)


def trainer_kwargs(cfg: DictConfig, device: torch.device) -> dict[str, Any]:
    """Lightning Trainer arguments from ``cfg.trainer``, with the accelerator following ``device``."""
    kw = OmegaConf.to_container(cfg.trainer, resolve=True)
    kw["accelerator"] = "gpu" if device.type == "cuda" else "cpu"
    if device.type == "cuda":
        kw["devices"] = [device.index or 0]
    return kw


def train(cfg: DictConfig) -> float:
    """Train heads on the reference traverse, evaluate every method, export the run.

    Returns:
        The multi-scale method's recall at 100 % precision (the sweep objective).
    """
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device)
    torch.manual_seed(int(cfg.seed))
    pair: RoutePair = instantiate(cfg.dataset)
    log.info("loaded %s: %d reference, %d query frames", pair.name, len(pair.reference), len(pair.query))

    init = None
    if cfg.get("init_from"):
        init = load_head_checkpoint(_checkpoint_file(cfg.init_from), map_location="cpu")
        log.info("fine-tuning from %s", cfg.init_from)
    init_pca = None if init is None or cfg.get("refit_pca") else _pca_from_state(init.extra_state["pca"])
    feats = compute_features(cfg, pair, device, pca=init_pca)
    if init is not None and init.bank.in_dim != feats.pca.out_dim:
        raise ValueError(
            f"init_from heads take {init.bank.in_dim}-d features but the refitted PCA gives "
            f"{feats.pca.out_dim}-d; set features.pca.n_components={init.bank.in_dim}"
        )

    scales = instantiate(cfg.scales.scales)
    tilings = _tilings(cfg, scales, pair)
    heads_cfg = cfg.heads
    bank = train_heads(
        feats.reference.to(device),
        tilings,
        instantiate(heads_cfg),
        output_dir=out / "heads",
        trainer=trainer_kwargs(cfg, device),
        seed=int(cfg.seed),
        init_state=None if init is None else init.bank,
        extra_state={
            "pca": {k: v.cpu() for k, v in feats.pca.state_dict().items()},
            "config": OmegaConf.to_container(cfg, resolve=False),
            "backbone_dim": feats.backbone_dim,
        },
    )
    _publish_checkpoint(out)
    scored = compare_methods(cfg, pair, feats, bank, device)
    export_run(instantiate(cfg.eval), out, pair, scored, run_info(cfg))
    return _objective(cfg, scored)


def evaluate(cfg: DictConfig) -> float:
    """Evaluate a saved run on ``cfg.dataset`` without training.

    Features, scales and heads come from the checkpoint; overriding ``features`` or
    ``scales`` on the command line with different ones fails with both named.
    """
    ckpt_path = _checkpoint_file(cfg.checkpoint)
    ckpt = load_head_checkpoint(ckpt_path, map_location="cpu")
    saved = OmegaConf.create(ckpt.extra_state["config"])
    cfg = _merge_saved(cfg, saved, ckpt_path)
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.device)
    torch.manual_seed(int(cfg.seed))
    pair: RoutePair = instantiate(cfg.dataset)
    pca = _pca_from_state(ckpt.extra_state["pca"])
    feats = compute_features(cfg, pair, device, pca=pca)
    if ckpt.bank.in_dim != feats.pca.out_dim:
        raise ValueError(
            f"{ckpt_path}: heads take {ckpt.bank.in_dim}-d features, PCA gives {feats.pca.out_dim}-d"
        )
    scored = compare_methods(cfg, pair, feats, ckpt.bank, device)
    export_run(instantiate(cfg.eval), out, pair, scored, run_info(cfg))
    return _objective(cfg, scored)


def compare_methods(
    cfg: DictConfig, pair: RoutePair, feats: Features, bank, device: torch.device
) -> RunEvaluation:
    """Run every method of ``cfg.methods`` on the same inputs and score each.

    Args:
        cfg: the run config (``methods``, ``matching``, ``pipeline``, ``scales.unit``).
        pair: the route pair. feats: PCA features of both traverses.
        bank: the trained heads. device: where matching runs.
    """
    inputs = build_inputs(
        pair, feats.reference, feats.query, bank, instantiate(cfg.matching), device,
        center_traverses=bool(cfg.pipeline.center_per_traverse),
        resample_step_m=cfg.pipeline.resample_step_m,
        scale_unit=cfg.scales.unit,
    )
    methods = {name: instantiate(node) for name, node in cfg.methods.items()}
    return evaluate_run(run_methods(methods, inputs), pair)


def run_info(cfg: DictConfig) -> dict[str, Any]:
    """The ``run`` block of ``metrics.json``: what produced the figures."""
    scales = OmegaConf.to_container(cfg.scales, resolve=True)
    return {
        "features": cfg.features.name,
        "scales": scales.get("scales", {}).get("records"),
        "scale_unit": scales.get("unit"),
        "seed": int(cfg.seed),
        "device": str(cfg.device),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


def _objective(cfg: DictConfig, scored: RunEvaluation) -> float:
    """The sweep objective: recall at 100 % precision of method ``cfg.objective``."""
    if cfg.objective not in scored.methods:
        raise ValueError(f"objective={cfg.objective!r} is not a result of this run; results: {list(scored.methods)}")
    return float(scored.methods[cfg.objective].metrics.recall_at_100p)


def _tilings(cfg: DictConfig, scales, pair: RoutePair):
    if cfg.scales.unit == "metres":
        dist = pair.reference.distance_along_m()
        if dist is None:
            raise ValueError(
                f"scales.unit=metres needs positions or odometry on the reference traverse "
                f"{pair.reference.name!r}; use scales.unit=frames"
            )
        return build_tilings(scales, distance_m=dist)
    return build_tilings(scales, n_frames=len(pair.reference))


def _pca_from_state(state: dict) -> PCA:
    pca = PCA()
    pca.load_state_dict(state)
    return pca


def _checkpoint_file(path: str | Path) -> Path:
    """A run directory or a ``.ckpt`` file -> the head checkpoint file."""
    path = Path(path).expanduser()
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"no checkpoint at {path}: pass a run directory holding {CHECKPOINT_NAME} or the file itself"
        )
    return path


def _publish_checkpoint(out: Path) -> None:
    """Copy the best head checkpoint to ``<run>/heads.ckpt`` atomically."""
    done = json.loads((out / "heads" / "heads_done.json").read_text())
    atomic_copy(done["best"], out / CHECKPOINT_NAME)


def _merge_saved(
    cfg: DictConfig, saved: DictConfig, ckpt_path: Path, overridden: set[str] | None = None
) -> DictConfig:
    """Take features/scales/heads from the checkpoint; refuse explicit overrides that differ.

    Args:
        cfg: this run's config. saved: the checkpoint's. ckpt_path: for messages.
        overridden: config groups set on the command line (default: Hydra's overrides).
    """
    overridden = _overridden_groups() if overridden is None else overridden
    merged = cfg.copy()
    OmegaConf.set_struct(merged, False)
    for group in ("features", "scales", "heads"):
        saved_group = saved[group]
        if group in overridden:
            mine = OmegaConf.to_container(cfg[group], resolve=False)
            theirs = OmegaConf.to_container(saved_group, resolve=False)
            if group != "heads" and mine != theirs:
                raise ValueError(
                    f"{ckpt_path} was trained with {group}={_describe(group, theirs)} but this run asks "
                    f"for {group}={_describe(group, mine)}; drop the {group} override to use the checkpoint's"
                )
        merged[group] = saved_group
    return merged


def _describe(group: str, node: dict) -> str:
    if group == "scales":
        recs = node.get("scales", {}).get("records")
        return f"{[r['size'] for r in recs]} {node.get('unit')}" if recs else json.dumps(node)
    if group == "features":
        return str(node.get("name"))
    return json.dumps(node)


def _overridden_groups() -> set[str]:
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():  # called from a notebook or a test, not the CLI
        return set()
    from hydra.core.override_parser.overrides_parser import OverridesParser

    overrides = OverridesParser.create().parse_overrides(list(HydraConfig.get().overrides.task))
    return {o.key_or_group.split(".")[0] for o in overrides}


__all__ = ["Features", "compare_methods", "compute_features", "evaluate", "resolve_device", "train"]
