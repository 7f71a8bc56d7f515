"""Every option of every config group composes, and builds the object it names."""

from pathlib import Path

import pytest
from hydra.utils import instantiate

from mspr_torch.baselines import SeqSLAM
from mspr_torch.heads import LMNNLoss
from mspr_torch.matching import SequenceMatcher
from mspr_torch.scales import Scale
from mspr_torch.verification import CoarseToFine
from tests.helpers import CONF_DIR, compose_config


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def test_groups_have_options():
    for group in ("dataset", "features", "scales", "heads", "trainer", "matching",
                  "verification", "methods", "baselines", "eval"):
        assert options(group), f"conf/{group}/ has no option"


@pytest.mark.parametrize("option", options("verification"))
def test_verification_options_build(option, tmp_path):
    cfg = compose_config("train", [f"verification={option}"], tmp_path)
    build = instantiate(cfg.verification)  # _partial_: the matcher comes at run time
    assert isinstance(build(matcher=instantiate(cfg.matching)), CoarseToFine)


@pytest.mark.parametrize("option", options("scales"))
def test_scale_options_build(option, tmp_path):
    cfg = compose_config("train", [f"scales={option}"], tmp_path)
    scales = instantiate(cfg.scales.scales)
    assert scales and all(isinstance(s, Scale) for s in scales)
    sizes = [s.size for s in scales]
    assert sizes == sorted(sizes)


def test_default_groups_build(tmp_path):
    cfg = compose_config("train", [], tmp_path)
    assert isinstance(instantiate(cfg.matching), SequenceMatcher)
    assert isinstance(instantiate(cfg.heads.loss), LMNNLoss)
    assert isinstance(instantiate(cfg.baselines), SeqSLAM)
    assert callable(instantiate(cfg.heads.optimizer))
    assert cfg.dataset._target_.endswith("load_synthetic")


@pytest.mark.parametrize("option", options("features"))
def test_feature_options_compose(option, tmp_path):
    cfg = compose_config("train", [f"features={option}"], tmp_path)
    assert cfg.features.name == option
    assert cfg.features.pca._target_.endswith("PCA")


@pytest.mark.parametrize("option", ["gardens_point", "corridor", "synthetic"])
def test_dataset_options_load(option, tmp_path):
    overrides = [f"dataset={option}"] + (["dataset.n_frames=120"] if option == "synthetic" else [])
    cfg = compose_config("train", overrides, tmp_path)
    if option != "synthetic" and not Path(cfg.dataset.data_dir).exists():
        pytest.skip(f"{cfg.dataset.data_dir} missing")
    pair = instantiate(cfg.dataset)
    assert pair.ground_truth.shape == (len(pair.query), len(pair.reference))


def test_datasets_needing_paths_say_so(tmp_path):
    cfg = compose_config("train", ["dataset=folders"], tmp_path)
    with pytest.raises(Exception, match="reference_dir"):
        instantiate(cfg.dataset)
    cfg = compose_config("train", ["dataset=eynsham", f"dataset.data_dir={tmp_path / 'none'}"], tmp_path)
    with pytest.raises(Exception, match="does not exist"):
        instantiate(cfg.dataset)


@pytest.mark.parametrize("option", options("experiment"))
def test_experiments_compose(option, tmp_path):
    cfg = compose_config("train", [f"+experiment={option}"], tmp_path)
    assert cfg.features.name == "gist"
    if option == "paper":
        assert cfg.verification.rule._target_.endswith("PaperRule")
        assert cfg.verification.hierarchy._target_.endswith("FullHierarchy")
        assert not cfg.pipeline.center_per_traverse
