"""conf/scales, conf/heads and conf/trainer compose and build their objects."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from mspr_torch.heads import LMNNLoss
from mspr_torch.scales import Scale

CONF = str(Path(__file__).resolve().parents[2] / "conf")


@pytest.mark.parametrize("name,sizes", [("default", [6, 12, 24, 48, 96]),
                                        ("paper", [6, 12, 24, 48, 96, 192])])
def test_scales_configs(name, sizes):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name=f"scales/{name}")
    scales = instantiate(cfg.scales.scales)
    assert [s.size for s in scales] == sizes and all(isinstance(s, Scale) for s in scales)
    assert cfg.scales.unit == "frames"


def test_heads_and_trainer_configs():
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        heads = compose(config_name="heads/lmnn").heads
        trainer = compose(config_name="trainer/default").trainer
    loss = instantiate(heads.loss)
    assert isinstance(loss, LMNNLoss) and loss.k_targets == 3 and loss.push_weight == 0.5
    assert callable(instantiate(heads.optimizer))
    assert {"accelerator", "devices", "max_epochs", "precision"} <= set(trainer)
