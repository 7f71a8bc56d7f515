"""Whole-image features: backbones (pixels, Gist, convnets), PCA and cached extraction."""

from mspr_torch.features.base import Backbone
from mspr_torch.features.convnet import ConvNetBackbone, EfficientNetLiteBackbone
from mspr_torch.features.extract import extract_features
from mspr_torch.features.gist import Gist
from mspr_torch.features.pca import PCA
from mspr_torch.features.pixels import PixelsBackbone

__all__ = [
    "PCA",
    "Backbone",
    "ConvNetBackbone",
    "EfficientNetLiteBackbone",
    "Gist",
    "PixelsBackbone",
    "extract_features",
]
