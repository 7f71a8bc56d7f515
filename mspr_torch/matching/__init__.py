"""Distances, sequence costs and single-scale sequence recognition (Chen et al. 2016, §3.5)."""

from mspr_torch.matching.centring import (
    CENTRING_MODES,
    RunningCentring,
    causal_centre,
    centre_pair,
    centring_mode,
)
from mspr_torch.matching.distances import (
    CenteredPair,
    center_per_traverse,
    pairwise_sq_dist,
    sliding_zscore,
    zscore_rows,
)
from mspr_torch.matching.resample import ResampledTraverse, match_to_frames, resample_by_distance
from mspr_torch.matching.sequence import sequence_cost, sequence_cost_speeds, speed_offsets
from mspr_torch.matching.single_scale import (
    ScaleDistances,
    ScaleWindowSums,
    ScaleEmbeddings,
    ScaleMatch,
    SequenceMatcher,
    anchor_offset,
    served_frames,
)
from mspr_torch.matching.speeds import (
    SpeedSearch,
    best_per_frame,
    common_scale_counts,
    interpolated_speed,
    query_steps,
    query_steps_along,
    speed_changing,
    speed_profile,
    steps_to_frames,
)

__all__ = [
    "CENTRING_MODES",
    "CenteredPair",
    "RunningCentring",
    "causal_centre",
    "centre_pair",
    "centring_mode",
    "ResampledTraverse",
    "ScaleDistances",
    "ScaleWindowSums",
    "ScaleEmbeddings",
    "ScaleMatch",
    "SequenceMatcher",
    "SpeedSearch",
    "anchor_offset",
    "best_per_frame",
    "common_scale_counts",
    "interpolated_speed",
    "center_per_traverse",
    "match_to_frames",
    "pairwise_sq_dist",
    "query_steps",
    "query_steps_along",
    "resample_by_distance",
    "sequence_cost",
    "sequence_cost_speeds",
    "served_frames",
    "sliding_zscore",
    "speed_offsets",
    "speed_changing",
    "speed_profile",
    "steps_to_frames",
    "zscore_rows",
]
