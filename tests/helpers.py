"""Hydra composition for tests: the project's own configs with fast overrides."""

from __future__ import annotations

from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

import mspr_torch.pipeline  # noqa: F401  (registers the config resolvers)
from mspr_torch.paths import PROJECT_ROOT

CONF_DIR = PROJECT_ROOT / "conf"

#: Settings that keep an end-to-end run to seconds on 2 CPU cores.
FAST = [
    "trainer.max_epochs=4",
    "trainer.enable_progress_bar=false",
    "heads.patience=2",
    "features.pca.n_components=32",
    "features.pca.variance_fraction=null",
]


def compose_config(name: str, overrides: list[str], output_dir: Path | None = None) -> DictConfig:
    """Compose ``conf/<name>.yaml`` with overrides (and an explicit output dir)."""
    extra = [f"paths.output_dir={output_dir}"] if output_dir is not None else []
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name=name, overrides=[*overrides, *extra])


def pixel_demo_parts(n_frames: int, sizes=(4, 8, 16), seed: int = 1):
    """A small demo route on 16x24 pixel features with perturbed (non-identity) heads.

    Returns:
        (pair, backbone, pca, reference (R, 12), query (Q, 12), bank).
    """
    import torch

    from mspr_torch.data.synthetic import load_synthetic
    from mspr_torch.features.extract import extract_features
    from mspr_torch.features.pca import PCA
    from mspr_torch.features.pixels import PixelsBackbone
    from mspr_torch.heads import HeadBank
    from mspr_torch.scales import Scale

    pair = load_synthetic(n_frames=n_frames, image_size=(32, 48), seed=seed)
    backbone = PixelsBackbone(image_size=(16, 24))
    ref_raw = extract_features(pair.reference, backbone, progress=False)
    pca = PCA(n_components=12).fit(ref_raw.double()).float()
    reference, query = pca(ref_raw), pca(extract_features(pair.query, backbone, progress=False))
    bank = HeadBank([Scale(size=s, offsets=2) for s in sizes], in_dim=12)
    with torch.no_grad():
        bank.L.add_(0.2 * torch.randn(bank.L.shape, generator=torch.Generator().manual_seed(1)))
    return pair, backbone, pca, reference, query, bank
