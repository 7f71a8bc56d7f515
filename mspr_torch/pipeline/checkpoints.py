"""Run checkpoints: where they are, publishing them, and the config they were trained with."""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from mspr_torch.features.pca import PCA
from mspr_torch.files import atomic_copy

CHECKPOINT_NAME = "heads.ckpt"


def pca_from_state(state: dict) -> PCA:
    """The fitted PCA of a checkpoint's ``extra_state["pca"]``."""
    pca = PCA()
    pca.load_state_dict(state)
    return pca


def checkpoint_file(path: str | Path) -> Path:
    """A run directory or a ``.ckpt`` file -> the head checkpoint file."""
    path = Path(path).expanduser()
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"no checkpoint at {path}: pass a run directory holding {CHECKPOINT_NAME} or the file itself"
        )
    return path


def publish_checkpoint(out: Path) -> None:
    """Copy the best head checkpoint to ``<run>/heads.ckpt`` atomically."""
    done = json.loads((out / "heads" / "heads_done.json").read_text())
    atomic_copy(done["best"], out / CHECKPOINT_NAME)


def merge_saved_config(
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
