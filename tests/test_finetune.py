"""Fine-tuning: heads started from a checkpoint and trained on a new route's reference."""

from __future__ import annotations

import json

import pytest
import torch
from hydra.utils import instantiate

import mspr_torch.pipeline as pipeline
from mspr_torch.pipeline.checkpoints import merge_saved_config, pca_from_state
from mspr_torch.data.synthetic import load_synthetic
from mspr_torch.data.writers import save_as_folders
from mspr_torch.scales import build_tilings
from mspr_torch.training import knn_accuracy, load_head_checkpoint, split_reference
from tests.helpers import FAST, compose_config

EPOCHS = ["trainer.max_epochs=20", "eval.plots=false", "~baselines", "features=pixels"]
SETTINGS = [x for x in FAST if not x.startswith("trainer.max_epochs")] + EPOCHS


def _held_out_accuracy(bank, ref_feats: torch.Tensor, tilings) -> float:
    """Mean over heads of held-out 1-NN place-field accuracy (the training's criterion)."""
    train_idx, val_idx = split_reference(len(ref_feats), 5)
    emb = bank.embed(ref_feats)  # (H, R, E)
    labels = torch.stack([t.labels for t in tilings])  # (H, R)
    acc = knn_accuracy(emb[:, val_idx], emb[:, train_idx], labels[:, val_idx], labels[:, train_idx])
    return float(acc.mean())


@pytest.mark.slow
def test_finetuned_heads_beat_the_unchanged_checkpoint_on_a_new_route(tmp_path):
    # Old route: the demo street (seed 0). New route: another street (seed 5, fewer
    # look-alikes), brought as two image folders with positions CSVs, as a user would.
    new = save_as_folders(load_synthetic(n_frames=300, seed=5, aliasing=0.2), tmp_path / "new")
    new_route = [
        "dataset=folders", f"dataset.reference_dir={new.reference_dir}",
        f"dataset.query_dir={new.query_dir}", f"dataset.reference_positions={new.reference_positions}",
        f"dataset.query_positions={new.query_positions}", "dataset.tolerance_m=3.0",
    ]
    cache = [f"paths.cache_dir={tmp_path / 'cache'}"]
    pipeline.train(compose_config("train", [*SETTINGS, "dataset.n_frames=300", *cache], tmp_path / "old"))
    pipeline.evaluate(compose_config("eval", [f"checkpoint={tmp_path / 'old'}", *new_route, *cache,
                                         "eval.plots=false", "~baselines"], tmp_path / "old_on_new"))
    pipeline.train(compose_config("train", [*SETTINGS, *new_route, *cache,
                                       f"init_from={tmp_path / 'old'}"], tmp_path / "tuned"))

    old = load_head_checkpoint(tmp_path / "old" / "heads.ckpt")
    tuned = load_head_checkpoint(tmp_path / "tuned" / "heads.ckpt")
    # PCA is kept (refit_pca=false): both banks see the same new-route features.
    assert torch.equal(old.extra_state["pca"]["components"], tuned.extra_state["pca"]["components"])
    cfg = compose_config("train", [*SETTINGS, *new_route, *cache], tmp_path / "features")
    pair = instantiate(cfg.dataset)
    feats = pipeline.compute_features(cfg, pair, torch.device("cpu"), pca=pca_from_state(old.extra_state["pca"]))
    tilings = build_tilings(old.bank.scales, n_frames=len(pair.reference))
    acc_old = _held_out_accuracy(old.bank, feats.reference, tilings)
    acc_tuned = _held_out_accuracy(tuned.bank, feats.reference, tilings)
    # Measured: 0.763 -> 0.843 held-out accuracy; multi_scale AUC 0.873 -> 0.897 and
    # R@100P 0.47 -> 0.55 on the new route's query traverse.
    assert acc_tuned > acc_old + 0.03

    before = json.loads((tmp_path / "old_on_new" / "metrics.json").read_text())["methods"]
    after = json.loads((tmp_path / "tuned" / "metrics.json").read_text())["methods"]
    assert after["multi_scale"]["auc"] >= before["multi_scale"]["auc"] - 0.01
