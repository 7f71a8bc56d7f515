"""The pipeline's stages: device, features, tilings, the compared methods, run info.

Each stage takes the run config (and the artifacts before it) and returns plain
objects; :mod:`mspr_torch.pipeline.recipes` chains them.
"""

from __future__ import annotations

import logging
import platform
from dataclasses import dataclass
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from mspr_torch.data.augment import AugmentedRoute, ConditionAugment, augmented_views
from mspr_torch.data.route import RoutePair
from mspr_torch.eval.suite import RunEvaluation, evaluate_run
from mspr_torch.features.extract import extract_features
from mspr_torch.features.pca import PCA
from mspr_torch.heads import HeadBank
from mspr_torch.methods import build_inputs, run_methods
from mspr_torch.matching import centring_mode
from mspr_torch.scales import Tiling, build_tilings
from mspr_torch.training import HeadTraining

log = logging.getLogger(__name__)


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
            f"checkpoint's backbone (drop the features override), or, when fine-tuning with "
            f"init_from, set refit_pca=true"
        )
    pca = pca.float()
    return Features(pca(ref_raw.float()), pca(qry_raw.float()), pca, backbone.out_dim)


def training_views(
    cfg: DictConfig, pair: RoutePair, feats: Features, settings: HeadTraining, device: torch.device
) -> torch.Tensor | None:
    """The reference frames under other conditions, as PCA features, for head training.

    The views are the pair's training traverses (``dataset.train_traverses``) and the
    augmented renderings of the reference (``heads.augment``), each through the run's
    backbone (cached) and the reference's PCA. With ``pipeline.center_per_traverse`` each
    view is centred on the reference's mean, as matching centres each traverse. The
    query is never among them.

    Returns:
        (V, R, P) float32, or None when there is no view or the heads are not learned.
    """
    if not settings.learn:
        return None
    routes = list(pair.training) if settings.use_training_traverses else []
    if settings.augment is not None:
        routes += augmented_views(pair.reference, settings.augment)
    if not routes:
        return None
    backbone = instantiate(cfg.features.backbone)
    kwargs = {"batch_size": int(cfg.features.batch_size), "device": device,
              "cache_dir": cfg.paths.get("cache_dir")}
    ref_mean = feats.reference.mean(0, keepdim=True)
    views = []
    for route in routes:
        view = feats.pca(extract_features(route, backbone, **kwargs).float())  # (R, P)
        if centring_mode(cfg.pipeline.center_per_traverse) != "none":
            # training data, not the query: the whole view's mean is fair to use
            view = view - view.mean(0, keepdim=True) + ref_mean
        views.append(view)
    return torch.stack(views)


def stream_state(pair: RoutePair, feats: Features) -> dict[str, Any]:
    """The checkpoint block a streaming localiser needs: the reference's PCA features and image shape."""
    dist = pair.reference.distance_along_m()
    return {
        "reference_features": feats.reference.cpu(),
        "frame_shape": [int(v) for v in pair.reference.image(0).shape],
        # for streaming on distance steps (None: the reference has no distance)
        "reference_distance_m": None if dist is None else torch.as_tensor(dist, dtype=torch.float64),
    }


def selection_views(cfg: DictConfig, pair: RoutePair, feats: Features, device: torch.device) -> torch.Tensor:
    """(1, R, P) one augmented view of the reference, for choices made on the reference alone.

    The first view of ``heads.augment`` when the heads train on views (its features are
    then already cached), else of the default :class:`ConditionAugment`. (Applying every
    change at once, probability 1, was tried: on GardensPoint every window still matches
    such a view perfectly, so it chooses the same.)
    """
    node = cfg.heads.get("augment") if "heads" in cfg else None
    augment = instantiate(node) if node is not None else ConditionAugment()
    backbone = instantiate(cfg.features.backbone)
    raw = extract_features(AugmentedRoute(pair.reference, augment, 0), backbone, batch_size=int(cfg.features.batch_size),
                           device=device, cache_dir=cfg.paths.get("cache_dir"))
    return feats.pca(raw.float())[None]


def trainer_kwargs(cfg: DictConfig, device: torch.device) -> dict[str, Any]:
    """Lightning Trainer arguments from ``cfg.trainer``, with the accelerator following ``device``."""
    kw = OmegaConf.to_container(cfg.trainer, resolve=True)
    kw["accelerator"] = "gpu" if device.type == "cuda" else "cpu"
    if device.type == "cuda":
        kw["devices"] = [device.index or 0]
    return kw


def tilings_for(cfg: DictConfig, scales, pair: RoutePair) -> list[Tiling]:
    """The reference traverse's tilings of ``scales``, in frames or metres (``cfg.scales.unit``)."""
    if cfg.scales.unit == "metres":
        dist = pair.reference.distance_along_m()
        if dist is None:
            raise ValueError(
                f"scales.unit=metres needs positions or odometry on the reference traverse "
                f"{pair.reference.name!r}; use scales.unit=frames"
            )
        return build_tilings(scales, distance_m=dist)
    return build_tilings(scales, n_frames=len(pair.reference))


def compare_methods(
    cfg: DictConfig, pair: RoutePair, feats: Features, bank: HeadBank, device: torch.device,
    trained: dict | None = None,
) -> RunEvaluation:
    """Run every method of ``cfg.methods`` on the same inputs and score each.

    Args:
        cfg: the run config (``methods``, ``matching``, ``pipeline``, ``scales.unit``).
        pair: the route pair. feats: PCA features of both traverses.
        bank: the trained heads. device: where matching runs.
        trained: state of methods that train on the reference (the SVM arrays), reused
            where it fits and added to; saved with the checkpoint. None: not kept.
    """
    inputs = build_inputs(
        pair, feats.reference, feats.query, bank, instantiate(cfg.matching), device,
        centring=centring_mode(cfg.pipeline.center_per_traverse),
        centring_warmup_frames=float(cfg.pipeline.get("centring_warmup_frames", 0.0)),
        resample_step_m=cfg.pipeline.resample_step_m,
        scale_unit=cfg.scales.unit,
        speed_search=instantiate(cfg.speed_search) if cfg.get("speed_search") else None,
        reference_views=selection_views(cfg, pair, feats, device),
    )
    methods = {name: instantiate(node) for name, node in cfg.methods.items()}
    for method in methods.values():
        if trained is not None and hasattr(method, "attach_store"):
            method.attach_store(trained)
    return evaluate_run(run_methods(methods, inputs), pair)


def distance_provenance(cfg: DictConfig, pair: RoutePair) -> dict[str, Any]:
    """Where the distance of distance resampling came from, and whether it is the ground truth's.

    When the query is resampled by the same positions its ground truth is built from,
    the evaluation is handed the alignment it is meant to find: recorded here (in
    ``metrics.json``) and logged as a warning. Give odometry separately to avoid it
    (``dataset.query_odometry``, :mod:`mspr_torch.data.odometry`).
    """
    step = cfg.pipeline.resample_step_m
    d_ref, d_qry = pair.reference.distance_along_m(), pair.query.distance_along_m()
    resampled = step not in (None, False, "none", "off") and d_ref is not None and d_qry is not None
    if not resampled:
        return {"resampled": False}

    def source(route) -> str:
        return "odometry" if route.odometry_m is not None else "positions"

    same = "metres" in pair.tolerance and "positions" in (source(pair.query), source(pair.reference))
    if same:
        log.warning(
            "distance resampling uses the %s positions, the ones the ground truth is built from: the "
            "evaluation is given the alignment it should find (recorded in metrics.json as "
            "distance.same_as_ground_truth). Give real odometry (dataset.query_odometry / "
            "reference_odometry) or set pipeline.resample_step_m=null",
            "query" if source(pair.query) == "positions" else "reference",
        )
    return {"resampled": True, "reference_source": source(pair.reference), "query_source": source(pair.query),
            "same_as_ground_truth": same}


def run_info(cfg: DictConfig, pair: RoutePair | None = None) -> dict[str, Any]:
    """The ``run`` block of ``metrics.json``: what produced the figures."""
    scales = OmegaConf.to_container(cfg.scales, resolve=True)
    centring = centring_mode(cfg.pipeline.center_per_traverse)
    extra = {} if pair is None else {"distance": distance_provenance(cfg, pair)}
    return {
        **extra,
        "features": cfg.features.name,
        # "offline": figures use whole-query statistics a robot does not have yet
        "query_statistics": "offline" if centring == "offline" else "causal",
        "query_centring": centring,
        "centring_warmup_frames": float(cfg.pipeline.get("centring_warmup_frames", 0.0)),
        "scales": scales.get("scales", {}).get("records"),
        "scale_unit": scales.get("unit"),
        "seed": int(cfg.seed),
        "device": str(cfg.device),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


def objective(cfg: DictConfig, scored: RunEvaluation) -> float:
    """The sweep objective: recall at 100 % precision of method ``cfg.objective``."""
    if cfg.objective not in scored.methods:
        raise ValueError(f"objective={cfg.objective!r} is not a result of this run; results: {list(scored.methods)}")
    return float(scored.methods[cfg.objective].metrics.recall_at_100p)
