"""Run checkpoints: where they are, publishing them, and the config they were trained with."""

from __future__ import annotations

import io
import json
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from mspr_torch.features.pca import PCA
from mspr_torch.files import atomic_copy, atomic_write_bytes
from mspr_torch.training.train import read_checkpoint

CHECKPOINT_NAME = "heads.ckpt"


def pca_from_state(state: dict) -> PCA:
    """The fitted PCA of a checkpoint's ``extra_state["pca"]``."""
    pca = PCA()
    pca.load_state_dict(state)
    return pca


def run_state(extra_state: dict, ckpt_path: Path, key: str):
    """``extra_state[key]`` of a run's checkpoint (``"pca"``, ``"config"``), or a clear error.

    Heads trained with :func:`mspr_torch.training.train_heads` outside the pipeline have
    neither; evaluation and fine-tuning of a PCA need a run's ``heads.ckpt``.
    """
    if key not in extra_state:
        raise ValueError(
            f"{ckpt_path}: head checkpoint without the run's {key!r} (extra_state holds "
            f"{sorted(extra_state)}); expected the {CHECKPOINT_NAME} of a train.py run"
        )
    return extra_state[key]


def checkpoint_file(path: str | Path) -> Path:
    """A run directory or a ``.ckpt`` file -> the head checkpoint file."""
    path = Path(path).expanduser()
    if path.is_dir():
        if not (path / CHECKPOINT_NAME).is_file():
            raise FileNotFoundError(
                f"{path}: run directory without {CHECKPOINT_NAME} (training unfinished, or not a "
                f"run directory); expected {path / CHECKPOINT_NAME} or a .ckpt file"
            )
        return path / CHECKPOINT_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"no checkpoint at {path}: pass a run directory holding {CHECKPOINT_NAME} or the file itself"
        )
    return path


def publish_checkpoint(out: Path) -> None:
    """Copy the best head checkpoint to ``<run>/heads.ckpt`` atomically."""
    done = json.loads((out / "heads" / "heads_done.json").read_text())
    atomic_copy(done["best"], out / CHECKPOINT_NAME)


def method_states(extra_state: dict) -> dict:
    """The trained state of methods that learn on the reference (``extra_state["methods"]``).

    A copy, one level deep per method, so a run adds to it without changing the
    checkpoint it came from; empty when the checkpoint has none.
    """
    return {k: dict(v) if isinstance(v, dict) else v for k, v in (extra_state.get("methods") or {}).items()}


def store_method_states(out: Path, states: dict) -> None:
    """Save ``states`` as ``extra_state["methods"]`` of ``<out>/heads.ckpt``, atomically.

    The states are tensors and plain values (read back with ``weights_only=True``).
    """
    if not states:
        return
    path = Path(out) / CHECKPOINT_NAME
    ckpt = read_checkpoint(path)
    meta = ckpt["mspr_heads"]
    meta["extra_state"] = {**(meta.get("extra_state") or {}), "methods": states}
    buffer = io.BytesIO()
    torch.save(ckpt, buffer)
    atomic_write_bytes(path, buffer.getvalue())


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
                ours, saved_desc = _describe(group, mine, theirs), _describe(group, theirs, mine)
                raise ValueError(
                    f"{ckpt_path} was trained with {group}={saved_desc} but this run asks "
                    f"for {group}={ours}; drop the {group} override to use the checkpoint's"
                )
        merged[group] = saved_group
    return merged


def _describe(group: str, node: dict, other: dict) -> str:
    """``node`` in a message, with the keys it differs from ``other`` in when its name does not tell."""
    if group == "scales":
        recs = node.get("scales", {}).get("records")
        return f"{[r['size'] for r in recs]} {node.get('unit')}" if recs else json.dumps(node)
    if group == "features":
        name = str(node.get("name"))
        if name != str(other.get("name")):
            return name
        # Same backbone name, other settings (e.g. features.pca.n_components): name them.
        diffs = _differences(node, other)
        return f"{name} ({', '.join(f'{k}={v}' for k, v in diffs.items())})"
    return json.dumps(node)


def _differences(node, other, prefix: str = "") -> dict[str, object]:
    """Dotted keys whose values in ``node`` differ from ``other`` (missing there: differ)."""
    if not isinstance(node, dict) or not isinstance(other, dict):
        return {} if node == other else {prefix.rstrip("."): node}
    out: dict[str, object] = {}
    for key in sorted(set(node) | set(other), key=str):
        out.update(_differences(node.get(key), other.get(key), f"{prefix}{key}."))
    return out


def _overridden_groups() -> set[str]:
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():  # called from a notebook or a test, not the CLI
        return set()
    from hydra.core.override_parser.overrides_parser import OverridesParser

    overrides = OverridesParser.create().parse_overrides(list(HydraConfig.get().overrides.task))
    return {o.key_or_group.split(".")[0] for o in overrides}
