"""conf/scales, conf/heads and conf/trainer compose and build their objects."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mspr_torch.data.augment import ConditionAugment
from mspr_torch.heads import LMNNLoss
from mspr_torch.scales import Scale
from mspr_torch.training import HeadTraining, RefreshSchedule

CONF = str(Path(__file__).resolve().parents[2] / "conf")


def _heads_config(name: str = "lmnn"):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name=f"heads/{name}").heads


@pytest.mark.parametrize("name,sizes", [("default", [6, 12, 24, 48, 96]),
                                        ("paper", [6, 12, 24, 48, 96, 192])])
def test_scales_configs(name, sizes):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name=f"scales/{name}")
    scales = instantiate(cfg.scales.scales)
    assert [s.size for s in scales] == sizes and all(isinstance(s, Scale) for s in scales)
    assert cfg.scales.unit == "frames"


def test_heads_and_trainer_configs():
    heads = _heads_config()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        trainer = compose(config_name="trainer/default").trainer
    loss = instantiate(heads.loss)
    assert isinstance(loss, LMNNLoss) and loss.k_targets == 3 and loss.push_weight == 0.5
    assert callable(instantiate(heads.optimizer))
    assert {"accelerator", "devices", "max_epochs", "precision"} <= set(trainer)


def test_paper_heads_config_is_the_papers_setting():
    settings = instantiate(_heads_config("paper"))
    assert isinstance(settings, HeadTraining)
    assert settings.learn and settings.augment is None and settings.shrinkage is None
    assert settings.out_dim is None and settings.batch_size == 256
    held_out = (settings.val_every, settings.val_knn_k, settings.patience, settings.min_delta)
    assert held_out == (5, 1, 5, 0.0)
    loss = settings.loss
    assert isinstance(loss, LMNNLoss)
    assert (loss.k_targets, loss.margin, loss.push_weight) == (3, 1.0, 0.5)
    assert (loss.max_chunk_elements, loss.max_candidates, loss.candidate_slack) == (2**24, 64, 0.5)
    assert settings.refresh == RefreshSchedule(every=1, tolerance=0.001, max_every=8)
    assert isinstance(settings.optimizer, functools.partial)
    opt = settings.optimizer([torch.nn.Parameter(torch.zeros(2))])
    assert isinstance(opt, torch.optim.Adam) and opt.defaults["lr"] == 0.01


def test_default_heads_config_trains_for_appearance_change():
    settings = instantiate(_heads_config())
    assert isinstance(settings, HeadTraining) and settings.learn
    assert isinstance(settings.augment, ConditionAugment) and settings.augment.views == 2
    assert settings.loss.search == "nearest" and settings.loss.max_candidates == 32
    assert settings.shrinkage == (0.0, 0.25, 0.5, 0.75, 1.0)
    assert (settings.val_every, settings.patience, settings.min_delta) == (5, 2, 0.002)


def test_none_heads_config_learns_nothing():
    settings = instantiate(_heads_config("none"))
    assert isinstance(settings, HeadTraining) and not settings.learn


@pytest.mark.parametrize("node,key", [(None, "patiense"), ("loss", "margn"), ("refresh", "evrey")])
def test_heads_config_with_a_typo_fails(node, key):
    cfg = _heads_config()
    OmegaConf.set_struct(cfg, False)  # as if the typo were in the file
    (cfg if node is None else cfg[node])[key] = 2
    with pytest.raises(Exception, match=f"unexpected keyword argument '{key}'"):
        instantiate(cfg)


def test_heads_config_values_are_checked():
    cfg = _heads_config()
    cfg.val_every = 1
    with pytest.raises(Exception, match="val_every must be >= 2"):
        instantiate(cfg)
