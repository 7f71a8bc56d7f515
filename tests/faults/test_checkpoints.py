"""Head checkpoints that are missing, damaged, foreign or of other sizes: clear errors.

Checkpoints are read as data (``torch.load(weights_only=True)``): real ones written by
``train_heads`` and the pipeline load without anything allow-listed, anything carrying
another pickled object is refused unrun. Every error names the file and what was
expected. The completion marker ``heads_done.json`` may be missing or garbled: the run
then resumes from its checkpoints.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import pickle
import shlex

import pytest
import torch
from omegaconf import OmegaConf

import mspr_torch.pipeline as pipeline
from mspr_torch.pipeline.checkpoints import merge_saved_config
from mspr_torch.scales import Scale, build_tilings
from mspr_torch.training import HeadTraining, load_head_bank, load_head_checkpoint, train_heads
from tests.helpers import FAST, compose_config

QUIET = {"enable_progress_bar": False, "enable_model_summary": False, "accelerator": "cpu"}
SETTINGS = HeadTraining(batch_size=40, patience=100)  # no early stop: runs end at max_epochs
STEPS_PER_EPOCH = 3  # 120 training frames of 150 (every 5th held out), batches of 40
DEMO = [*FAST, "dataset.n_frames=200", "eval.plots=false", "~methods.seqslam"]


def walk_features(n: int = 150, p: int = 8, seed: int = 0) -> torch.Tensor:
    """(n, p) a seeded random walk: neighbouring frames look alike, as along a route."""
    g = torch.Generator().manual_seed(seed)
    return torch.cumsum(0.3 * torch.randn(n, p, generator=g), 0) + 0.5 * torch.randn(n, p, generator=g)


@pytest.fixture(scope="module")
def problem():
    x = walk_features()
    return x, build_tilings([Scale(6, 2), Scale(12, 2)], n_frames=x.shape[0])


def _train(problem, out, max_epochs: int = 2, **kw):
    x, tilings = problem
    return train_heads(x, tilings, SETTINGS, output_dir=out, seed=3,
                       trainer={**QUIET, "max_epochs": max_epochs}, **kw)


@pytest.fixture(scope="module")
def heads_run(problem, tmp_path_factory):
    """A 2-epoch train_heads run with a PCA state and a plain config as extra state."""
    out = tmp_path_factory.mktemp("heads")
    g = torch.Generator().manual_seed(1)
    extra = {"pca": {"mean": torch.randn(8, generator=g)},
             "config": {"features": {"name": "walk", "dims": [8, None]}, "seed": 3, "lr": 0.01}}
    _train(problem, out, extra_state=extra)
    return out


@pytest.fixture(scope="module")
def last_ckpt(heads_run):
    return heads_run / "checkpoints" / "last.ckpt"


class Stowaway:
    """A class of this test module: unpickling an instance imports and builds it."""

    def __init__(self):
        self.cargo = [1, 2, 3]


class Tripwire:
    """Unpickled, runs a shell command that creates ``marker``."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {shlex.quote(str(self.marker))}",)


def _with(last_ckpt, dst, obj):
    """A copy of a real checkpoint carrying ``obj`` inside its ``mspr_heads`` extra state."""
    ckpt = torch.load(last_ckpt, weights_only=True)
    ckpt["mspr_heads"]["extra_state"]["note"] = obj
    torch.save(ckpt, dst)
    return dst


# --- real checkpoints are plain data -------------------------------------------------


def test_train_heads_checkpoints_load_weights_only(heads_run, problem, tmp_path):
    # Every file train_heads writes (best, last, and the learn=False shortcut) holds only
    # tensors and plain containers: nothing has to be allow-listed.
    untrained = tmp_path / "untrained"
    x, tilings = problem
    train_heads(x, tilings, HeadTraining(learn=False), output_dir=untrained, trainer=QUIET)
    files = [*sorted((heads_run / "checkpoints").glob("*.ckpt")),
             *sorted((untrained / "checkpoints").glob("*.ckpt"))]
    assert len(files) == 3
    for f in files:
        raw = torch.load(f, map_location="cpu", weights_only=True)
        assert raw["mspr_heads"]["in_dim"] == 8, f
    ckpt = load_head_checkpoint(heads_run / "checkpoints" / "last.ckpt")
    assert ckpt.extra_state["config"] == {"features": {"name": "walk", "dims": [8, None]},
                                          "seed": 3, "lr": 0.01}
    assert (ckpt.epoch, ckpt.global_step) == (1, 2 * STEPS_PER_EPOCH)


# --- missing and foreign files ---------------------------------------------------------


def test_missing_file_is_named(tmp_path):
    path = tmp_path / "nowhere" / "last.ckpt"
    with pytest.raises(FileNotFoundError, match=rf"{path}: no such file \(expected a head checkpoint"):
        load_head_checkpoint(path)


def test_random_bytes_are_not_a_checkpoint(tmp_path):
    path = tmp_path / "noise.ckpt"
    path.write_bytes(torch.randint(0, 256, (4096,), generator=torch.Generator().manual_seed(0),
                                   dtype=torch.uint8).numpy().tobytes())
    with pytest.raises(ValueError, match=rf"{path}: not a readable head checkpoint \(truncated, corrupt"
                                         r".*: UnpicklingError: Unsupported operand") as err:
        load_head_checkpoint(path)
    assert "weights_only" not in str(err.value)  # no advice to load it unsafely


def test_torch_file_without_head_block(tmp_path):
    path = tmp_path / "weights.pt"
    torch.save({"state_dict": {"bank.L": torch.eye(3)[None]}, "epoch": 0}, path)
    with pytest.raises(ValueError, match=rf"{path} has no 'mspr_heads' block: not a head checkpoint"
                                         r".*found keys \['epoch', 'state_dict'\]"):
        load_head_checkpoint(path)


def test_torch_file_of_a_bare_tensor(tmp_path):
    path = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), path)
    with pytest.raises(ValueError, match=rf"{path}: not a head checkpoint: it holds a Tensor"):
        load_head_checkpoint(path)


def test_head_block_without_heads(last_ckpt, tmp_path):
    ckpt = torch.load(last_ckpt, weights_only=True)
    del ckpt["state_dict"]["bank.L"], ckpt["mspr_heads"]["labels"]
    path = tmp_path / "hollow.ckpt"
    torch.save(ckpt, path)
    with pytest.raises(ValueError, match=rf"{path}: incomplete head checkpoint, missing "
                                         r"\['labels', \"state_dict\['bank.L'\]\"\]"):
        load_head_checkpoint(path)


@pytest.mark.parametrize("keep", [0.0, 0.1, 0.5, 0.999])
def test_truncated_copy_is_named_not_a_torch_trace(last_ckpt, tmp_path, keep):
    data = last_ckpt.read_bytes()
    path = tmp_path / "cut.ckpt"
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ValueError, match=rf"{path}: not a readable head checkpoint \(truncated") as err:
        load_head_checkpoint(path)
    assert err.value.__cause__ is not None  # torch's own error is kept as the cause


def test_sound_file_keeps_the_cause_of_other_failures(last_ckpt):
    # An intact checkpoint that fails for another reason (here: where its tensors go) is
    # not called damaged: torch's own error comes through.
    def nowhere(storage, location):
        raise RuntimeError("no room for tensors here")

    with pytest.raises(RuntimeError, match="no room for tensors here"):
        load_head_checkpoint(last_ckpt, map_location=nowhere)


# --- pickled objects are refused, never run --------------------------------------------


def test_tripwire_payload_is_live(tmp_path):
    # The payload below would create its marker if unpickled: the refusals mean something.
    marker = tmp_path / "ran"
    pickle.loads(pickle.dumps(Tripwire(marker)))
    assert marker.exists()


def test_pickled_code_is_refused_unrun(last_ckpt, tmp_path):
    marker = tmp_path / "ran"
    path = _with(last_ckpt, tmp_path / "tripwire.ckpt", Tripwire(marker))
    with pytest.raises(ValueError, match=rf"{path}: not a plain head checkpoint: .*refused without "
                                         r"loading them \(GLOBAL posix\.system\)$") as err:
        load_head_checkpoint(path)
    assert not marker.exists()
    assert "weights_only" not in str(err.value)  # no advice to load it unsafely


def test_pickled_instance_is_refused(last_ckpt, tmp_path):
    path = _with(last_ckpt, tmp_path / "stowaway.ckpt", Stowaway())
    with pytest.raises(ValueError, match=rf"{path}: not a plain head checkpoint.*"
                                         r"\(GLOBAL tests\.faults\.test_checkpoints\.Stowaway\)$"):
        load_head_checkpoint(path)


# --- other sizes -----------------------------------------------------------------------


def test_other_feature_size_names_both(last_ckpt):
    with pytest.raises(ValueError, match=rf"{last_ckpt}: heads were trained on 8-d features, "
                                         r"but the current features are 16-d"):
        load_head_bank(last_ckpt, expected_in_dim=16)
    assert load_head_bank(last_ckpt, expected_in_dim=8).in_dim == 8


# --- the completion marker -------------------------------------------------------------


def _log_epochs(out) -> list[set[int]]:
    """The epochs each logger version of ``out`` recorded, oldest version first (none: empty)."""
    versions = sorted((out / "logs").glob("version_*"), key=lambda d: int(d.name.split("_")[1]))
    return [_csv_epochs(v / "metrics.csv") for v in versions]


def _csv_epochs(path) -> set[int]:
    if not path.is_file():  # a version that logged nothing writes no metrics.csv
        return set()
    return {int(r["epoch"]) for r in csv.DictReader(path.open()) if r.get("epoch")}


def test_missing_marker_reloads_a_finished_run(problem, tmp_path):
    first = _train(problem, tmp_path)
    done = json.loads((tmp_path / "heads_done.json").read_text())
    (tmp_path / "heads_done.json").unlink()
    again = _train(problem, tmp_path)
    torch.testing.assert_close(again.L, first.L, rtol=0, atol=0)
    assert json.loads((tmp_path / "heads_done.json").read_text()) == done  # written again
    last = load_head_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    assert (last.epoch, last.global_step) == (1, 2 * STEPS_PER_EPOCH)  # nothing trained on top
    epochs = _log_epochs(tmp_path)
    assert epochs[0] == {0, 1} and epochs[1:] == [set()]  # the rerun logged no epoch


def test_missing_marker_resumes_a_longer_run(problem, tmp_path):
    _train(problem, tmp_path)
    (tmp_path / "heads_done.json").unlink()
    _train(problem, tmp_path, max_epochs=3)
    last = load_head_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    assert (last.epoch, last.global_step) == (2, 3 * STEPS_PER_EPOCH)
    assert _log_epochs(tmp_path)[-1] == {2}  # continued from epoch 2, not retrained from 0
    assert json.loads((tmp_path / "heads_done.json").read_text())["max_epochs"] == 3


@pytest.mark.parametrize("garbage", [b'{"best": "/tmp/x", "fing', b"\x00\xff\xfe not json", b"[1, 2]"])
def test_garbled_marker_is_ignored_with_a_warning(problem, tmp_path, caplog, garbage):
    first = _train(problem, tmp_path)
    done = json.loads((tmp_path / "heads_done.json").read_text())
    (tmp_path / "heads_done.json").write_bytes(garbage)
    with caplog.at_level(logging.WARNING, logger="mspr_torch.training.train"):
        again = _train(problem, tmp_path)
    torch.testing.assert_close(again.L, first.L, rtol=0, atol=0)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(f"completion marker {tmp_path / 'heads_done.json'}" in m for m in warned), warned
    assert json.loads((tmp_path / "heads_done.json").read_text()) == done  # repaired


# --- through the pipeline ----------------------------------------------------------------


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory):
    """One fast demo training run: its directory and its feature cache."""
    root = tmp_path_factory.mktemp("pipeline")
    cache = root / "cache"
    pipeline.train(compose_config("train", [*DEMO, f"paths.cache_dir={cache}"], root / "run"))
    return root / "run", cache


def _eval_cfg(checkpoint, cache, out, extra=()):
    return compose_config("eval", [*DEMO, f"paths.cache_dir={cache}", f"checkpoint={checkpoint}",
                                   *extra], out)


def _edited_run_ckpt(pipeline_run, dst, edit):
    """A copy of the run's heads.ckpt with ``edit(mspr_heads block)`` applied."""
    ckpt = torch.load(pipeline_run[0] / "heads.ckpt", weights_only=True)
    edit(ckpt["mspr_heads"])
    torch.save(ckpt, dst)
    return dst


def test_pipeline_checkpoints_load_weights_only(pipeline_run):
    run, _ = pipeline_run
    files = [run / "heads.ckpt", *sorted((run / "heads" / "checkpoints").glob("*.ckpt"))]
    assert len(files) >= 3
    for f in files:
        raw = torch.load(f, map_location="cpu", weights_only=True)
        assert raw["mspr_heads"]["extra_state"]["config"]["features"]["name"] == "gist", f


def test_eval_run_directory_without_checkpoint(pipeline_run, tmp_path):
    empty = tmp_path / "empty_run"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match=rf"{empty}: run directory without heads.ckpt"):
        pipeline.evaluate(_eval_cfg(empty, pipeline_run[1], tmp_path / "out"))


def test_eval_path_that_does_not_exist(pipeline_run, tmp_path):
    path = tmp_path / "gone.ckpt"
    with pytest.raises(FileNotFoundError, match=rf"no checkpoint at {path}: pass a run directory"):
        pipeline.evaluate(_eval_cfg(path, pipeline_run[1], tmp_path / "out"))


def test_eval_truncated_checkpoint(pipeline_run, tmp_path):
    data = (pipeline_run[0] / "heads.ckpt").read_bytes()
    path = tmp_path / "heads.ckpt"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=rf"{path}: not a readable head checkpoint \(truncated"):
        pipeline.evaluate(_eval_cfg(tmp_path, pipeline_run[1], tmp_path / "out"))


def test_eval_refuses_pickled_code(pipeline_run, tmp_path):
    marker = tmp_path / "ran"
    path = _edited_run_ckpt(pipeline_run, tmp_path / "heads.ckpt",
                            lambda meta: meta["extra_state"].update(note=Tripwire(marker)))
    with pytest.raises(ValueError, match=rf"{path}: not a plain head checkpoint"):
        pipeline.evaluate(_eval_cfg(path, pipeline_run[1], tmp_path / "out"))
    assert not marker.exists()


def test_eval_head_checkpoint_without_run_config(pipeline_run, last_ckpt, tmp_path):
    # Heads from train_heads alone carry no run config: eval needs a run's heads.ckpt.
    bare = tmp_path / "bare.ckpt"
    ckpt = torch.load(last_ckpt, weights_only=True)
    ckpt["mspr_heads"]["extra_state"] = {}
    torch.save(ckpt, bare)
    with pytest.raises(ValueError, match=rf"{bare}: head checkpoint without the run's 'config'"):
        pipeline.evaluate(_eval_cfg(bare, pipeline_run[1], tmp_path / "out"))


def test_eval_pca_of_another_backbone_size(pipeline_run, tmp_path):
    def widen(meta):  # a PCA fitted on 520-d backbone features; gist gives 512-d
        pca = meta["extra_state"]["pca"]
        pca["mean"] = torch.cat([pca["mean"], torch.zeros(8)])
        pca["components"] = torch.cat([pca["components"], torch.zeros(pca["components"].shape[0], 8)], 1)

    path = _edited_run_ckpt(pipeline_run, tmp_path / "heads.ckpt", widen)
    with pytest.raises(ValueError, match=r"the checkpoint's PCA expects 520-d backbone features but "
                                         r"features=gist gives 512-d features"):
        pipeline.evaluate(_eval_cfg(path, pipeline_run[1], tmp_path / "out"))


def test_eval_pca_of_another_output_size(pipeline_run, tmp_path):
    def narrow(meta):  # a PCA keeping 16 components; the heads take 32
        pca = meta["extra_state"]["pca"]
        for key in ("components", "scale", "explained_variance", "explained_variance_ratio"):
            pca[key] = pca[key][:16]

    path = _edited_run_ckpt(pipeline_run, tmp_path / "heads.ckpt", narrow)
    with pytest.raises(ValueError, match=rf"{path}: heads take 32-d features, PCA gives 16-d"):
        pipeline.evaluate(_eval_cfg(path, pipeline_run[1], tmp_path / "out"))


def test_init_from_against_refitted_pca_of_another_size(pipeline_run, tmp_path):
    run, cache = pipeline_run
    settings = [x for x in DEMO if not x.startswith("features.pca.n_components")]
    cfg = compose_config("train", [*settings, f"paths.cache_dir={cache}", f"init_from={run}",
                                   "refit_pca=true", "features.pca.n_components=16"], tmp_path)
    with pytest.raises(ValueError, match=rf"{run / 'heads.ckpt'}: init_from heads take 32-d features "
                                         r"but the refitted PCA gives 16-d; set "
                                         r"features.pca.n_components=32"):
        pipeline.train(cfg)
    assert not (tmp_path / "heads").exists()  # refused before any training


def test_eval_features_override_that_disagrees(pipeline_run, tmp_path):
    run, cache = pipeline_run
    path = run / "heads.ckpt"
    saved = OmegaConf.create(load_head_checkpoint(path).extra_state["config"])
    other = _eval_cfg(run, cache, tmp_path, ["features=pixels"])
    with pytest.raises(ValueError, match=rf"{path} was trained with features=gist but this run asks "
                                         r"for features=pixels; drop the features override"):
        merge_saved_config(other, saved, path, overridden={"features"})
    # Same backbone, other settings: the differing keys are named, both ways.
    settings = [x for x in DEMO if not x.startswith("features.pca.n_components")]
    resized = compose_config("eval", [*settings, f"checkpoint={run}", "features.pca.n_components=16"],
                             tmp_path)
    with pytest.raises(ValueError, match=r"trained with features=gist \(pca.n_components=32\) but this "
                                         r"run asks for features=gist \(pca.n_components=16\)"):
        merge_saved_config(resized, saved, path, overridden={"features"})
    # Not overridden: the checkpoint's features are used.
    merged = merge_saved_config(other, saved, path, overridden=set())
    assert merged.features.name == "gist"
