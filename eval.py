"""Evaluate a saved run on a route pair, without training.

    python eval.py checkpoint=outputs/train/<run>/heads.ckpt dataset=gardens_point
"""

import hydra
from omegaconf import DictConfig

import mspr_torch.pipeline as pipeline


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> float:
    return pipeline.evaluate(cfg)


if __name__ == "__main__":
    main()
