"""The heads in the pipeline: never trained on the query, ``heads=none``, training traverses."""

from __future__ import annotations

import json

import pytest
import torch

import mspr_torch.pipeline as pipeline
from mspr_torch.data import Route, RoutePair
from mspr_torch.data.loaders import load_folders, load_gardens_point
from mspr_torch.training import load_head_checkpoint
from tests.helpers import FAST, compose_config

DEMO = ["dataset.n_frames=240", "~methods.seqslam", "~methods.single_scale", "eval.plots=false"]


def _train(tmp_path, name, overrides):
    out = tmp_path / name
    fast = [o for o in FAST if "heads=none" not in overrides or not o.startswith("heads.")]
    cfg = compose_config("train", [*fast, *DEMO, f"paths.cache_dir={tmp_path / 'cache'}", *overrides], out)
    pipeline.train(cfg)
    return out


def test_heads_never_see_the_query(tmp_path):
    # Two runs whose queries differ in appearance, speed and lane, the reference the same:
    # every input of head training (PCA, augmented views, training traverses, early
    # stopping, shrinkage) comes from the reference side, so the heads are identical.
    a = _train(tmp_path, "a", ["dataset.train_conditions=[0.5]"])
    b = _train(tmp_path, "b", ["dataset.train_conditions=[0.5]", "dataset.appearance_change=0.2",
                               "dataset.query_speed_range=[1.1,1.4]", "dataset.query_lateral_m=2.5"])
    qa, qb = (json.loads((r / "metrics.json").read_text())["dataset"] for r in (a, b))
    assert qa["n_query"] != qb["n_query"]  # the queries really differ
    assert qa["training"] == ["synthetic_dusk0.5_train"]
    ca, cb = load_head_checkpoint(a / "heads.ckpt"), load_head_checkpoint(b / "heads.ckpt")
    assert torch.equal(ca.bank.L, cb.bank.L) and torch.equal(ca.shrinkage, cb.shrinkage)
    assert not torch.equal(ca.bank.L, torch.eye(32).expand_as(ca.bank.L))  # something was learned
    # and the rest of the checkpoint: PCA, the streaming block, the tilings; the saved
    # config differs only where the command lines did (the query's settings)
    ea, eb = ca.extra_state, cb.extra_state
    assert ea["pca"].keys() == eb["pca"].keys() and all(torch.equal(ea["pca"][k], eb["pca"][k]) for k in ea["pca"])
    assert torch.equal(ea["stream"]["reference_features"], eb["stream"]["reference_features"])
    assert ea["stream"]["frame_shape"] == eb["stream"]["frame_shape"]
    assert all(torch.equal(ta.labels, tb.labels) for ta, tb in zip(ca.tilings, cb.tilings))
    da, db = ea["config"]["dataset"], eb["config"]["dataset"]
    assert {k for k in da if da[k] != db[k]} == {"appearance_change", "query_speed_range", "query_lateral_m"}
    assert {k: v for k, v in ea["config"].items() if k not in ("dataset", "paths")} == \
        {k: v for k, v in eb["config"].items() if k not in ("dataset", "paths")}


def test_heads_none_is_the_euclidean_metric(tmp_path):
    out = _train(tmp_path, "none", ["heads=none"])
    methods = json.loads((out / "metrics.json").read_text())["methods"]
    assert methods["multi_scale"] == methods["multi_scale_euclidean"]
    learned_nn = {k: v for k, v in methods["nearest_neighbour_learned"].items() if k != "head"}
    assert learned_nn == methods["nearest_neighbour"]
    ckpt = load_head_checkpoint(out / "heads.ckpt")
    assert torch.equal(ckpt.bank.L, torch.eye(32).expand_as(ckpt.bank.L))


def test_the_query_cannot_be_a_training_traverse(gardens_point_dir, tmp_path):
    with pytest.raises(ValueError, match="is the query traverse"):
        load_gardens_point(data_dir=gardens_point_dir, reference="day_left", query="night_right",
                           train_traverses=["night_right"])
    pair = load_gardens_point(data_dir=gardens_point_dir, reference="day_left", query="night_right",
                              train_traverses=["day_right"])
    assert [r.name for r in pair.training] == ["day_right"]
    with pytest.raises(ValueError, match="the query must never be used for training"):
        RoutePair(pair.name, pair.reference, pair.query, pair.ground_truth, training=(pair.query,))
    with pytest.raises(ValueError, match="is the query folder"):
        load_folders(reference_dir=gardens_point_dir / "day_left", query_dir=gardens_point_dir / "night_right",
                     train_traverses=[gardens_point_dir / "night_right"])
    cut = Route(name="cut", frames=pair.reference.frames[:50])
    with pytest.raises(ValueError, match="aligned frame by frame"):
        RoutePair(pair.name, pair.reference, pair.query, pair.ground_truth, training=(cut,))
