"""The backbone interface shared by every feature extractor.

A backbone maps a batch of images to feature vectors. Images enter as float
tensors in [0, 1], RGB, already resized to the backbone's ``input_size`` by
:meth:`Backbone.prepare` (CPU, OpenCV, one frame at a time), so that ``forward``
is pure batched torch and runs on any device. Fixed filters are buffers.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn


class Backbone(nn.Module):
    """Base class: images (B, C, H, W) float in [0, 1] -> features (B, D).

    Subclasses set ``out_dim`` (D) and ``input_size`` ((H, W) that ``forward``
    expects) in ``__init__``, so both are known before anything runs, and
    implement ``forward``. Device and dtype follow the input.
    """

    out_dim: int
    input_size: tuple[int, int]
    #: OpenCV interpolation used by ``prepare`` (INTER_AREA suits downsampling).
    interpolation: int = cv2.INTER_AREA

    def prepare(self, image: np.ndarray) -> np.ndarray:
        """Resize one decoded frame to ``input_size``.

        Args:
            image: (H0, W0, 3) uint8 RGB.

        Returns:
            (H, W, 3) uint8 RGB with (H, W) = ``input_size``.
        """
        h, w = self.input_size
        if image.shape[:2] == (h, w):
            return image
        return cv2.resize(image, (w, h), interpolation=self.interpolation)

    def config(self) -> dict:
        """JSON-able description of everything that changes the output (for feature caches)."""
        raise NotImplementedError


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)


def rgb_to_gray(images: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) RGB -> (B, 1, H, W) luma (ITU-R BT.601, as OpenCV and MATLAB rgb2gray).

    A single-channel input is returned unchanged.
    """
    if images.shape[1] == 1:
        return images
    if images.shape[1] != 3:
        raise ValueError(f"images must have 1 or 3 channels, got shape {tuple(images.shape)}")
    w = images.new_tensor([0.2989, 0.5870, 0.1140]).view(1, 3, 1, 1)
    return (images * w).sum(dim=1, keepdim=True)
