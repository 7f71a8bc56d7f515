"""Routes, route pairs, ground truth and dataset loaders."""

from mspr_torch.data.ground_truth import (
    frame_tolerance_mask,
    load_vpr_bench_mask,
    metre_tolerance_mask,
)
from mspr_torch.data.images import ImageDecodeError, list_images, load_image
from mspr_torch.data.route import Route, RoutePair
from mspr_torch.data.variants import speed_variant, true_speed, with_query_frames

__all__ = [
    "ImageDecodeError",
    "Route",
    "RoutePair",
    "frame_tolerance_mask",
    "list_images",
    "load_image",
    "load_vpr_bench_mask",
    "metre_tolerance_mask",
    "speed_variant",
    "true_speed",
    "with_query_frames",
]
