"""Arrays of SVMs per scale with cross-scale coherence (Chen et al., ICRA 2014).

The arrays are trained on the reference features only (:mod:`mspr_torch.svm.training`)
and read in the sequence index space of the inputs (frames, or distance steps when both
traverses are resampled by distance); answers map back to the original query frames
like every sequence method's. The query's speed is taken as the reference's (no speed
hypotheses): with distance, resampling already makes it so.
"""

from __future__ import annotations

import logging
from collections.abc import MutableMapping
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from mspr_torch.match import Match
from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput, MethodResult
from mspr_torch.svm import ArrayStore, SVMSettings, cut_segments, frame_scores, query_windows, recognise

log = logging.getLogger(__name__)

#: The key of the SVM arrays in the run's store of trained method state.
STORE_KEY = "svm_arrays"


class SVMArrays(Method):
    """One SVM array per scale, combined by coherence on the finest scale.

    Results: ``<name>`` (the first ``max_scales`` scales, or all), and with three or more
    scales ``<name>_k<n>`` for 2 <= n < that count (metrics.json only): the first n
    scales, for the 1-2-3 scale comparison of the paper.

    Args:
        settings: the SVM settings (``conf/svm``).
        max_scales: use only the finest this many scales (1: a single scale); None: all.
        top_k: ranked answers kept (recall@K).
    """

    def __init__(self, *, settings: SVMSettings, max_scales: int | None = None, top_k: int = 5) -> None:
        if not isinstance(settings, SVMSettings):
            raise TypeError(f"settings must be an SVMSettings (conf/svm), got {type(settings).__name__}")
        if max_scales is not None and not 1 <= int(max_scales) <= len(settings.scales):
            raise ValueError(f"max_scales must be in 1..{len(settings.scales)} (svm.scales), got {max_scales!r}")
        self.settings = settings
        self.max_scales = None if max_scales is None else int(max_scales)
        self.top_k = int(top_k)
        self.store = ArrayStore()

    def attach_store(self, states: MutableMapping[str, Any]) -> None:
        """Keep trained arrays in ``states`` (the run's, saved with its checkpoint)."""
        self.store = ArrayStore(states.setdefault(STORE_KEY, {}))

    def run(self, name: str, inputs: MethodInputs) -> MethodOutput:
        s = self.settings
        base = inputs.euclidean[0]
        query, ref = base.query[0], base.ref[0]  # (Q', P), (R', P) in the sequence index space
        sizes = index_lengths(s, inputs)[: self.max_scales or len(s.scales)]
        segments = [cut_segments(ref.shape[0], n, name=f"s{v:g}") for n, v in zip(sizes, s.scales)]
        arrays = [self.store.get(ref, seg, s) for seg in segments]
        scores = [frame_scores(a, query, s.score) for a in arrays]
        windows = query_windows(query.shape[0], sizes[0], s.query_segments)
        counts = [len(sizes)] + list(range(2, len(sizes)))
        matches = recognise(scores, segments, windows, s.aggregation, counts, top_k=self.top_k, finest=s.finest)
        extra = {
            "scales": [f"{v:g}" for v in s.scales[: len(sizes)]], "unit": s.unit,
            "segment_lengths": sizes, "C": [a.c for a in arrays],
            "gamma_multiple": [a.gamma_multiple for a in arrays],
            "cv_accuracy": [a.cv_accuracy for a in arrays],
        }
        results = [MethodResult(name, inputs.to_frames(at_equal_speed(matches[len(sizes)])).cpu(), extra)]
        for n in range(2, len(sizes)):
            results.append(MethodResult(f"{name}_k{n}", inputs.to_frames(at_equal_speed(matches[n])).cpu(),
                                        {**extra, "n_scales": n}, headline=False))
        return MethodOutput(tuple(results))


def at_equal_speed(match: Match) -> Match:
    """The arrays read a query window against the reference one for one: speed 1 where answered."""
    speed = torch.where(match.index >= 0, 1.0, float("nan")).to(torch.float64)
    return replace(match, speed=speed)


def index_lengths(settings: SVMSettings, inputs: MethodInputs) -> list[int]:
    """Segment length of each scale in the sequence index space (frames or distance steps).

    Frames count as index units as they are (as the sequence methods' windows do);
    metres divide by the distance step (the resampling's, else the reference's median
    frame spacing).

    Raises:
        ValueError: metres without distance on the reference, or two scales that round
            to the same length (naming them).
    """
    if settings.unit == "frames":
        return [int(v) for v in settings.scales]
    if inputs.resampled is not None:
        step = inputs.resampled[1].step_m
    else:
        dist = inputs.pair.reference.distance_along_m()
        if dist is None:
            raise ValueError(
                f"svm.unit=metres needs positions or odometry on the reference traverse "
                f"{inputs.pair.reference.name!r}; use svm.unit=frames"
            )
        step = float(np.median(np.diff(dist)))
    sizes = [max(1, int(round(v / step))) for v in settings.scales]
    if len(set(sizes)) < len(sizes):
        raise ValueError(
            f"svm.scales {list(settings.scales)} m give segment lengths {sizes} at {step:.3g} m per step; "
            f"two scales coincide, make them further apart"
        )
    return sizes
