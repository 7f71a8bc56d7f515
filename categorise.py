"""Place categorisation: train a linear SVM on labelled images, report test accuracy.

    python categorise.py dataset.data_dir=/data/15scenes              # HOUP, 100 train per class
    python categorise.py dataset.data_dir=/data/15scenes features=gist dataset.train_per_class=50
"""

import hydra
from hydra.utils import instantiate
from omegaconf import DictConfig

import mspr_torch.pipeline as pipeline
from mspr_torch.categorise import run_categorisation
from mspr_torch.matmul import set_cpu_matmul


@hydra.main(version_base="1.3", config_path="conf", config_name="categorise")
def main(cfg: DictConfig) -> float:
    set_cpu_matmul(str(cfg.get("cpu_matmul", "auto")))
    result = run_categorisation(
        instantiate(cfg.dataset),
        instantiate(cfg.features.backbone),
        instantiate(cfg.features.pca),
        instantiate(cfg.classifier),
        cfg.paths.output_dir,
        device=pipeline.resolve_device(cfg.device),
        batch_size=int(cfg.features.batch_size),
        cache_dir=cfg.paths.get("cache_dir"),
        plots=bool(cfg.plots),
        run={"features": cfg.features.name, "seed": int(cfg.seed)},
    )
    return result.accuracy


if __name__ == "__main__":
    main()
