"""The SVM arrays as a compared method: real routes, checkpointed arrays, config wiring."""

from __future__ import annotations

import pytest
import torch
from hydra.utils import instantiate

import mspr_torch.svm.store as store_module
from mspr_torch.eval.suite import evaluate_run
from mspr_torch.methods import SVMArrays, build_inputs, run_methods
from mspr_torch.pipeline.checkpoints import method_states, store_method_states
from mspr_torch.pipeline.stages import centring_mode, compute_features, tilings_for, trainer_kwargs
from mspr_torch.svm import ArrayStore, SVMSettings, cut_segments
from mspr_torch.training import train_heads
from mspr_torch.training.train import read_checkpoint
from tests.helpers import compose_config

# GardensPoint day_right -> night_right, the run's Gist + PCA features (heads=none: only
# the SVMs train). Measured here: default svm_multi_scale R@100P 0.85 / AUC 0.90, two
# scales 0.60 / 0.73, svm_single_scale 0.65 / 0.84; svm=paper 0.25 / 0.25 (its SVMs
# rarely fire on night frames, so most segments get no coherent answer). 20 disjoint
# query segments move R@100P in steps of 0.05: the floors sit 3-4 steps below the
# measurement (BLAS, libsvm and feature-cache differences). On this pair three scales
# beat one, and the default beats the paper setting by far (docs/svm.md).
GP_R100P_FLOOR = {"svm_multi_scale": 0.65, "svm_single_scale": 0.45}
GP_AUC_FLOOR = {"svm_multi_scale": 0.8, "svm_single_scale": 0.75}


def _inputs(overrides, tmp_path):
    # the run's own features (Gist, PCA) from the shared feature cache; heads=none trains nothing
    cfg = compose_config("train", ["heads=none", "device=cpu", "trainer.enable_progress_bar=false",
                                   *overrides], tmp_path)
    dev = torch.device("cpu")
    pair = instantiate(cfg.dataset)
    feats = compute_features(cfg, pair, dev)
    tilings = tilings_for(cfg, instantiate(cfg.scales.scales), pair)
    bank = train_heads(feats.reference, tilings, instantiate(cfg.heads), output_dir=tmp_path / "heads",
                       trainer=trainer_kwargs(cfg, dev), seed=0)
    inputs = build_inputs(
        pair, feats.reference, feats.query, bank, instantiate(cfg.matching), dev,
        centring=centring_mode(cfg.pipeline.center_per_traverse),
        centring_warmup_frames=float(cfg.pipeline.get("centring_warmup_frames", 0.0)),
        resample_step_m=cfg.pipeline.resample_step_m, scale_unit=cfg.scales.unit,
    )
    return cfg, pair, inputs


def test_gardens_point_night(gardens_point_dir, tmp_path):
    cfg, pair, inputs = _inputs(["dataset=gardens_point", "dataset.reference=day_right",
                                 "dataset.query=night_right"], tmp_path)
    paper = compose_config("train", ["svm=paper"]).svm
    methods = {
        "svm_multi_scale": instantiate(cfg.methods.svm_multi_scale),
        "svm_single_scale": instantiate(cfg.methods.svm_single_scale),
        "svm_paper": SVMArrays(settings=instantiate(paper)),
    }
    trained = {}
    for m in methods.values():
        m.attach_store(trained)
    run = run_methods(methods, inputs)
    for name, result in run.results.items():  # the arrays match one for one: speed 1 where answered
        answered = result.match.index >= 0
        assert answered.any() and torch.equal(result.match.speed.isnan(), ~answered), name
        assert (result.match.speed[answered] == 1.0).all(), name
    scored = evaluate_run(run, pair).methods
    got = {k: (v.metrics.recall_at_100p, v.metrics.auc) for k, v in scored.items()}
    assert set(got) == {"svm_multi_scale", "svm_multi_scale_k2", "svm_single_scale", "svm_paper", "svm_paper_k2"}
    for name in GP_R100P_FLOOR:
        assert got[name][0] >= GP_R100P_FLOOR[name], (name, got[name])
        assert got[name][1] >= GP_AUC_FLOOR[name], (name, got[name])
    assert got["svm_multi_scale"][1] > got["svm_single_scale"][1], got
    assert got["svm_multi_scale"][1] > got["svm_paper"][1] + 0.4, got
    # the single scale reused the finest array: 3 default arrays + 3 paper arrays were trained
    assert len(trained["svm_arrays"]) == 6


def test_checkpointed_arrays_are_reused_not_retrained(tmp_path, monkeypatch):
    gen = torch.Generator().manual_seed(0)
    ref = torch.cumsum(torch.randn(60, 6, generator=gen, dtype=torch.float64), 0)
    settings = SVMSettings(scales=(10, 20), c_grid=(1.0, 10.0), gamma_grid=(1.0,))
    segs = [cut_segments(60, 10), cut_segments(60, 20)]
    trained: dict = {}
    store = ArrayStore(trained.setdefault("svm_arrays", {}))
    arrays = [store.get(ref, s, settings) for s in segs]
    # a run checkpoint (only the block store_method_states touches), saved and read as data
    torch.save({"mspr_heads": {"extra_state": {"pca": {"mean": torch.zeros(3)}}}}, tmp_path / "heads.ckpt")
    store_method_states(tmp_path, trained)
    ckpt = read_checkpoint(tmp_path / "heads.ckpt")
    extra = ckpt["mspr_heads"]["extra_state"]
    assert torch.equal(extra["pca"]["mean"], torch.zeros(3))  # the rest of the checkpoint is kept

    def refuse(*args, **kwargs):
        raise AssertionError("an array in the checkpoint was trained again")

    monkeypatch.setattr(store_module, "train_array", refuse)
    reloaded = ArrayStore(method_states(extra)["svm_arrays"])
    query = torch.randn(15, 6, generator=gen, dtype=torch.float64)
    for seg, array in zip(segs, arrays):
        assert torch.equal(reloaded.get(ref, seg, settings).decision(query), array.decision(query))
    # another reference (or other settings) is not served a stale array
    with pytest.raises(AssertionError, match="trained again"):
        reloaded.get(ref + 1.0, segs[0], settings)


def test_svm_group_composes_and_paper_is_the_published_setting():
    default = instantiate(compose_config("train", []).svm)
    paper = instantiate(compose_config("train", ["svm=paper"]).svm)
    assert isinstance(default, SVMSettings) and default.scales == (10.0, 20.0, 30.0)
    assert (paper.negatives, paper.score, paper.aggregation, paper.query_segments) == \
        ("all", "positive", "mean", "disjoint")
    cfg = compose_config("train", [])
    assert list(cfg.methods)[-2:] == ["svm_multi_scale", "svm_single_scale"]
    assert instantiate(cfg.methods.svm_single_scale).max_scales == 1


def test_metres_become_distance_steps():
    from types import SimpleNamespace

    from mspr_torch.methods.svm import index_lengths

    metres = SVMSettings(scales=(200, 400, 600), unit="metres")
    resampled = SimpleNamespace(resampled=(None, SimpleNamespace(step_m=6.7)))
    assert index_lengths(metres, resampled) == [30, 60, 90]  # Eynsham's 200, 400, 600 m at 6.7 m
    no_distance = SimpleNamespace(resampled=None, pair=SimpleNamespace(
        reference=SimpleNamespace(name="day", distance_along_m=lambda: None)))
    with pytest.raises(ValueError, match="svm.unit=metres needs positions or odometry on the reference traverse 'day'"):
        index_lengths(metres, no_distance)
    coarse = SimpleNamespace(resampled=(None, SimpleNamespace(step_m=500.0)))
    with pytest.raises(ValueError, match=r"give segment lengths \[1, 1, 1\]"):
        index_lengths(metres, coarse)
