"""Arrays of SVMs per scale with cross-scale coherence (Chen et al., ICRA 2014).

The arrays are trained on the reference features only (:mod:`mspr_torch.svm.training`)
and read in the sequence index space of the inputs (frames, or distance steps when both
traverses are resampled by distance); answers map back to the original query frames
like every sequence method's. Without distance the query's speed is unknown; with
``speed_search`` the arrays read the query under the same speed hypotheses, stops and
speed profile as the other multi-scale methods (:mod:`mspr_torch.methods.speed_stages`):
each per-frame SVM score is computed once, and a hypothesis shows the query's frames
repeated or skipped.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, MutableMapping
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from mspr_torch.match import Match
from mspr_torch.matching import best_per_frame
from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput, MethodResult
from mspr_torch.methods.speed_stages import search_speeds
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
        speed_search: read the query under the inputs' speed hypotheses, when they carry
            any (the stages every multi-scale method shares); False: at equal speed only.
            Off by default: the arrays' short aligned windows already tolerate a speed
            that varies, and the hypotheses cost the demo route's varying-speed query
            AUC (measured in ``docs/svm.md``).
    """

    def __init__(
        self, *, settings: SVMSettings, max_scales: int | None = None, top_k: int = 5, speed_search: bool = False
    ) -> None:
        if not isinstance(settings, SVMSettings):
            raise TypeError(f"settings must be an SVMSettings (conf/svm), got {type(settings).__name__}")
        if max_scales is not None and not 1 <= int(max_scales) <= len(settings.scales):
            raise ValueError(f"max_scales must be in 1..{len(settings.scales)} (svm.scales), got {max_scales!r}")
        self.settings = settings
        self.max_scales = None if max_scales is None else int(max_scales)
        self.top_k = int(top_k)
        if not isinstance(speed_search, bool):
            raise ValueError(f"speed_search must be true or false, got {speed_search!r}")
        self.speed_search = speed_search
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
        # per-frame scores once: a speed hypothesis shows the query's frames repeated or skipped
        scores = [frame_scores(a, query, s.score) for a in arrays]  # per scale (Q', n_p)
        counts = [len(sizes)] + list(range(2, len(sizes)))

        def verify(hyps: list, scale_limit: torch.Tensor | None = None) -> list[dict[int, Match]]:
            # search_speeds gets no sizes from here, so it never caps the scales
            out = []
            for hyp in hyps:
                rows = scores if hyp.steps is None else [x[hyp.steps.frames.to(x.device)] for x in scores]
                windows = query_windows(rows[0].shape[0], sizes[0], s.query_segments)
                out.append(recognise(rows, segments, windows, s.aggregation, counts,
                                     top_k=self.top_k, finest=s.finest))
            return out

        def answers(n: int) -> Callable[[Any, dict[int, Match]], Match]:
            return lambda hyp, matches: with_speed(hyp.to_frames(matches[n]))

        if not self.speed_search:
            inputs = replace(inputs, speed=None, stationary=None)  # the query as it is (or on distance steps)
        # the speed is chosen on all scales; fewer scales keep each frame's best of those hypotheses
        stage = search_speeds(inputs, "euclidean", verify, answers(len(sizes)))
        extra = {
            "scales": [f"{v:g}" for v in s.scales[: len(sizes)]], "unit": s.unit,
            "segment_lengths": sizes, "C": [a.c for a in arrays],
            "gamma_multiple": [a.gamma_multiple for a in arrays],
            "cv_accuracy": [a.cv_accuracy for a in arrays],
        }
        if inputs.speed_search:
            extra["speed_hypotheses"] = stage.n_verified
        results = [MethodResult(name, stage.match.cpu(), extra)]
        for n in range(2, len(sizes)):
            fewer = [answers(n)(hyp, matches) for hyp, matches in stage.runs]
            match = best_per_frame(fewer, inputs.speed_smoothing)[0]
            results.append(MethodResult(f"{name}_k{n}", match.cpu(), {**extra, "n_scales": n}, headline=False))
        return MethodOutput(tuple(results))


def with_speed(match: Match) -> Match:
    """A match without a speed (the query as it is, or on distance steps): speed 1 where answered.

    The arrays then read a query window against the reference one for one.
    """
    if match.speed is not None:
        return match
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
