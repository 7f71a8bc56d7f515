"""Localise a camera stream (image folder or video file) against a trained run, frame by frame.

    python localise.py checkpoint=outputs/train/<run> source=path/to/frames
    python localise.py checkpoint=outputs/train/<run> source=drive.mp4 live_plot=live.png threshold=-2.5
"""

import hydra
from omegaconf import DictConfig

from mspr_torch.online.run import localise


@hydra.main(version_base="1.3", config_path="conf", config_name="localise")
def main(cfg: DictConfig) -> None:
    localise(cfg)


if __name__ == "__main__":
    main()
