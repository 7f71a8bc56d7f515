"""The stages of speed search that every multi-scale method runs alike.

Without distance to resample by, a multi-scale method verifies the query under every
constant speed hypothesis of the grid (every scale of a hypothesis sees the query
resampled alike), holds the query's stops where the grid's answers place them, and
verifies it again along the speed profile the grid's answers trace and around it
(:mod:`mspr_torch.matching.speeds`). Each frame keeps the most confident answer of the
last stage. What "verify" means is the method's own (coarse-to-fine sequence
verification, SVM arrays); the stages are shared so that every multi-scale method
meets a speed change the same way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import torch

from mspr_torch.match import Match
from mspr_torch.matching import best_per_frame, interpolated_speed, speed_changing, speed_profile
from mspr_torch.methods.inputs import MethodInputs, SpeedHypothesis

#: ``(hypotheses, scale_limit) -> one result per hypothesis`` (the method's own verification);
#: ``scale_limit``: None, or (Q,) long, the hierarchy (its smallest scales) that the windows
#: anchored at each query frame are verified with (``CoarseToFine``'s ``scale_limit``).
#: With a :data:`Relimit`, also called as ``(hypotheses, None, L)``: verify, and prepare each
#: result to be answered later as if limited to the L smallest scales (``alternative_limit``).
Verify = Callable[..., list[Any]]
#: ``(hypothesis, its result prepared for L, scale_limit) -> the result under scale_limit``,
#: without verifying again (``CoarseToFine.with_scale_limit``).
Relimit = Callable[[SpeedHypothesis, Any, torch.Tensor], Any]
#: ``(hypothesis, its result) -> Match over the Q query frames`` (the answers to compare).
FrameMatch = Callable[[SpeedHypothesis, Any], Match]


@dataclass(frozen=True)
class SpeedStage:
    """The hypotheses of one stage, their results, and each frame's most confident answer.

    Attributes:
        runs: (hypothesis, the method's result) per hypothesis verified.
        match: per query frame the most confident answer (a Match over the Q frames).
        winner: (Q,) long index into ``runs`` of each frame's answer.
        n_verified: hypotheses verified over all stages up to this one.
    """

    runs: list[tuple[SpeedHypothesis, Any]]
    match: Match
    winner: torch.Tensor
    n_verified: int


def verify_stage(
    hyps: list[SpeedHypothesis],
    verify: Verify,
    frame_match: FrameMatch,
    inputs: MethodInputs,
    n_before: int = 0,
    scale_limit: torch.Tensor | None = None,
) -> SpeedStage:
    """Verify ``hyps`` (with a hierarchy of ``scale_limit`` scales per query frame) and keep each frame's most confident answer."""
    return stage_of(hyps, verify(hyps, scale_limit), frame_match, inputs, n_before)


def stage_of(
    hyps: list[SpeedHypothesis], results: list[Any], frame_match: FrameMatch, inputs: MethodInputs, n_before: int = 0
) -> SpeedStage:
    """The stage of verified hypotheses: each frame keeps its most confident answer."""
    runs = list(zip(hyps, results))
    match, winner = best_per_frame([frame_match(h, r) for h, r in runs], inputs.speed_smoothing)
    return SpeedStage(runs, match, winner, n_before + len(runs))


def changing_scale_cap(changing: torch.Tensor, short: int | None, n_scales: int) -> torch.Tensor | None:
    """(Q,) long, the scales per query frame: ``short`` where the speed changes, all elsewhere.

    A window is matched along one straight line of the (Q, R) plane. Where the speed
    changes, the true path bends, and a long window's ends drift off any line by
    frames: its scale adds a confident wrong vote (on the demo route at 0.7-1.3x,
    96-frame windows alone reach AUC 0.43 where 24-frame windows reach 0.97).

    Args:
        changing: (Q,) bool, :func:`~mspr_torch.matching.speed_changing`.
        short: :meth:`~mspr_torch.matching.SpeedSearch.short_scales` (None: no limit).
        n_scales: the scales of the hierarchy.

    Returns:
        None where no frame is limited.
    """
    if short is None or not bool(changing.any()):
        return None
    return torch.where(changing, torch.tensor(short), torch.tensor(n_scales)).long()


def search_speeds(
    inputs: MethodInputs,
    embeddings: str,
    verify: Verify,
    frame_match: FrameMatch,
    sizes: list[int] | None = None,
    relimit: Relimit | None = None,
) -> SpeedStage:
    """The query verified under the inputs' speed hypotheses, stage by stage.

    Without speed search this is one stage of one hypothesis (the query as it is, or on
    distance steps). With it: the grid of constant speeds; the grid again with the
    query's stops held where the grid's answers place them (when there are any); then,
    when ``speed_search.profile_frames`` > 0, the speed profile the grid traces times
    each refinement factor (``profile=grid``), and/or the finest scale's monotone
    alignment's profile (``alignment``, ``both``), whose answers replace the grid's
    (``keep_grid``: they compete frame by frame; ``changing_ratio``: they compete where
    the profile is changing).

    Args:
        inputs: the run's inputs.
        embeddings: "learned" or "euclidean": whose scales the hypotheses carry (and
            whose finest scale the alignment reads).
        verify: the method's verification of a list of hypotheses.
        frame_match: a hypothesis's result as answers over the query frames.
        sizes: the method's window lengths in query frames, smallest first, when its
            verification takes a per-frame scale cap: where the speed is changing
            (``changing_ratio``), the profile's and the grid's answers there use only
            the windows of at most ``speed_search.changing_max_frames`` frames
            (:func:`changing_scale_cap`). None: every scale everywhere.
        relimit: how the method answers a grid result again with that cap, when its
            verification can prepare for it (``verify(hyps, None, L)``): the grid's
            windows are then not verified twice. None: the grid is verified again.

    Returns:
        The last stage.
    """
    source = inputs.speed.profile if inputs.speed_search and inputs.resampled is None else "grid"
    candidates: list[SpeedHypothesis] = []
    stage = None
    grid = compete = cap = None
    if source in ("grid", "both"):
        # the grid's windows answered with the short scales too, for where the speed turns out to change
        short = _short_scales(inputs, sizes, source) if relimit is not None else None

        def verify_grid(hyps: list[SpeedHypothesis], n_before: int = 0) -> SpeedStage:
            results = verify(hyps, None) if short is None else verify(hyps, None, short)
            return stage_of(hyps, results, frame_match, inputs, n_before)

        stage = verify_grid(list(inputs.hypotheses(embeddings)))
        if inputs.speed_search and inputs.speed_profile_frames:
            # where the query stands still alone (placed by the grid's answers): the grid again,
            # those stops held (letting the unheld answers compete brings back their confident
            # false matches after the stop)
            hold = inputs.stops_to_hold(stage.match.index)
            if hold is not None:
                stage = verify_grid(list(inputs.hypotheses(embeddings, hold)), stage.n_verified)
            # again along the speed profile the grid found, and around it
            estimate = interpolated_speed([frame_match(h, r) for h, r in stage.runs], [h.speed for h, _ in stage.runs])
            profile = speed_profile(estimate, inputs.speed_profile_frames, skip=hold)
            candidates += [inputs.along(embeddings, profile * f, hold) for f in inputs.refine_factors]
            if inputs.speed.keep_grid:
                grid, compete = stage, None
            elif inputs.speed.changing_ratio is not None and source == "grid":  # the alignment follows changes
                recent = None
                if inputs.speed.changing_lag_frames:  # the profile lagging the speed is a change too
                    recent = speed_profile(estimate, inputs.speed.changing_lag_frames, skip=hold)
                compete = speed_changing(profile, inputs.speed.changing_ratio, inputs.speed.changing_frames,
                                         settle=inputs.speed_profile_frames - 1, recent=recent)
                grid = stage if bool(compete.any()) else None
                if grid is not None and sizes is not None:
                    cap = changing_scale_cap(compete, inputs.speed.short_scales(sizes), len(sizes))
                if cap is not None and short is not None:  # the grid's answers with the short scales there
                    grid = stage_of([h for h, _ in stage.runs], [relimit(h, r, cap) for h, r in stage.runs],
                                    frame_match, inputs, stage.n_verified)
                elif cap is not None:  # the grid again, its answers where the speed changes on short windows
                    grid = verify_stage([h for h, _ in stage.runs], verify, frame_match, inputs,
                                        stage.n_verified, scale_limit=cap)
    if source in ("alignment", "both"):
        # one visual odometer for all scales: the finest scale's frames aligned monotonically
        fine = inputs.scales(embeddings)[0]
        profile = inputs.speed.alignment.profile(fine.query[0], fine.ref[0])
        candidates += [inputs.along(embeddings, profile * f) for f in inputs.speed.alignment.refine_factors]
    if not candidates:
        return stage
    n_before = (0 if stage is None else stage.n_verified) + (0 if cap is None else len(grid.runs))
    stage = verify_stage(candidates, verify, frame_match, inputs, n_before, scale_limit=cap)
    if grid is not None:  # the grid's own answers compete with the profile's (where the speed changes)
        rival = grid.match
        if compete is not None:  # elsewhere the grid's answers cannot win
            shut = torch.where(compete.to(rival.cost.device), rival.cost, torch.full_like(rival.cost, float("inf")))
            rival = replace(rival, cost=shut)
        both, pick = best_per_frame([stage.match, rival])
        winner = torch.where(pick == 0, stage.winner, grid.winner + len(stage.runs))
        stage = SpeedStage(stage.runs + grid.runs, both, winner, stage.n_verified)
    return stage


def _short_scales(inputs: MethodInputs, sizes: list[int] | None, source: str) -> int | None:
    """The scales where the speed changes (:meth:`~mspr_torch.matching.SpeedSearch.short_scales`),
    when the grid's answers may have to compete with them; None when they never do."""
    speed = inputs.speed
    if (sizes is None or not inputs.speed_search or not inputs.speed_profile_frames or source != "grid"
            or speed.keep_grid or speed.changing_ratio is None):
        return None
    return speed.short_scales(sizes)
