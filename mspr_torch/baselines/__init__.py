"""Baselines: SeqSLAM (OpenSeqSLAM defaults) and single-frame nearest neighbour."""

from mspr_torch.baselines.nearest import nearest_neighbour
from mspr_torch.baselines.seqslam import (
    SeqSLAM,
    TrajectorySearch,
    enhance_contrast,
    make_velocities,
    preprocess_route,
    sad_difference_matrix,
    seqslam_preprocess,
    trajectory_search,
)

__all__ = [
    "SeqSLAM",
    "TrajectorySearch",
    "enhance_contrast",
    "make_velocities",
    "nearest_neighbour",
    "preprocess_route",
    "sad_difference_matrix",
    "seqslam_preprocess",
    "trajectory_search",
]
