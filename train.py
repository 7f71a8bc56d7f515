"""Train the multi-scale heads on a route pair and evaluate every method.

    python train.py                                   # built-in demo route
    python train.py dataset=gardens_point features=gist dataset.query=night_right
"""

import hydra
from omegaconf import DictConfig

import mspr_torch.pipeline as pipeline


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float:
    return pipeline.train(cfg)


if __name__ == "__main__":
    main()
