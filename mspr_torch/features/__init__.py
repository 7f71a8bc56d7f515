"""Whole-image features: backbones (pixels, Gist, HOUP, convnets), PCA and cached extraction."""

from mspr_torch.features.base import Backbone
from mspr_torch.features.block_pca import BlockPCA
from mspr_torch.features.convnet import ConvNetBackbone, EfficientNetLiteBackbone
from mspr_torch.features.extract import extract_features
from mspr_torch.features.gist import Gist
from mspr_torch.features.houp import HOUP
from mspr_torch.features.pca import PCA
from mspr_torch.features.pixels import PixelsBackbone

__all__ = [
    "HOUP",
    "PCA",
    "Backbone",
    "BlockPCA",
    "ConvNetBackbone",
    "EfficientNetLiteBackbone",
    "Gist",
    "PixelsBackbone",
    "extract_features",
]
