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
