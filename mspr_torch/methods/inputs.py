"""The inputs every method shares: the same features, heads, matcher and index space.

When both traverses carry distance (odometry or positions) and a resampling step is
given, sequence matching runs on frames resampled to uniform distance steps (a query
driven at another speed then still lies on the diagonal) and answers map back to the
original frames. Without distance, sequence methods try speed hypotheses
(:mod:`mspr_torch.matching.speeds`): :meth:`MethodInputs.hypotheses` gives each one's
per-scale inputs and the map of its answers back to the query frames.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from mspr_torch.data.route import RoutePair
from mspr_torch.distances import check_finite_frames
from mspr_torch.heads import HeadBank
from mspr_torch.match import Match
from mspr_torch.matching import (
    ResampledTraverse,
    ScaleDistances,
    ScaleEmbeddings,
    SequenceMatcher,
    SpeedSearch,
    centre_pair,
    match_to_frames,
    query_steps,
    query_steps_along,
    resample_by_distance,
    steps_to_frames,
)
from mspr_torch.matching.stationary import stationary_frames, stops_to_hold

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class MethodInputs:
    """What every method is given.

    Attributes:
        pair: the route pair (images for SeqSLAM; ground truth is not for methods).
        query: (Q, P) PCA features of the query frames, on ``device``.
        reference: (R, P) PCA features of the reference frames.
        bank: the trained heads, in eval mode, on ``device``.
        matcher: the sequence matcher built from ``conf/matching``.
        learned: per scale whose window fits, ScaleEmbeddings of the heads (query
            (M, Q', E), ref (M, R', E)) in the sequence index space, smallest first.
        euclidean: the same windows on the PCA features (one identity "head").
        resampled: (query, reference) distance resampling, or None (frames as they are).
        device: where matching runs.
        speed: the speed search sequence methods run, or None (equal speed only).
        reference_views: (V, R, P) the reference frames under other conditions (augmented
            renderings), centred like the reference: data for choices made on the
            reference alone (e.g. a window length), never the query's. None: none.
        stationary: (query (Q,), reference (R,)) bool, the frames that repeat the previous
            one (:mod:`mspr_torch.matching.stationary`), when speed search looks for stops;
            None otherwise.
    """

    pair: RoutePair
    query: torch.Tensor
    reference: torch.Tensor
    bank: HeadBank
    matcher: SequenceMatcher
    learned: tuple[ScaleEmbeddings, ...]
    euclidean: tuple[ScaleEmbeddings, ...]
    resampled: tuple[ResampledTraverse, ResampledTraverse] | None
    device: torch.device
    speed: SpeedSearch | None = None
    reference_views: torch.Tensor | None = None
    stationary: tuple[torch.Tensor, torch.Tensor] | None = None
    _shared: dict = field(default_factory=dict, repr=False)

    @property
    def speeds(self) -> tuple[float, ...]:
        """The speed hypotheses, 1.0 first; ``(1.0,)`` without speed search."""
        return (1.0,) if self.speed is None else self.speed.speeds

    @property
    def speed_smoothing(self) -> int:
        """Frames of the causal cost mean that picks each frame's speed."""
        return 1 if self.speed is None else self.speed.smoothing_frames

    @property
    def speed_profile_frames(self) -> int:
        """Frames of the speed profile's running median; 0: no refinement (nor on distance steps)."""
        return 0 if self.speed is None or self.resampled is not None else self.speed.profile_frames

    @property
    def refine_factors(self) -> tuple[float, ...]:
        """Relative speeds around the profile, 1.0 first."""
        return (1.0,) if self.speed is None else self.speed.refine_factors

    @property
    def index_space(self) -> str:
        """The index space of sequence matching: "frames" or "distance steps"."""
        return "frames" if self.resampled is None else "distance steps"

    def to_frames(self, match: Match) -> Match:
        """A Match in the sequence index space, mapped to the original query frames."""
        if self.resampled is None:
            return match
        return match_to_frames(match, self.resampled[0], self.resampled[1])

    @property
    def speed_search(self) -> bool:
        """Whether sequence methods try more than one speed."""
        return self.speeds != (1.0,)

    def hypotheses(self, embeddings: str, hold: torch.Tensor | None = None) -> Iterator[SpeedHypothesis]:
        """Each speed hypothesis's per-scale inputs and the map of its answers to frames.

        Equal speed (1.0) is the inputs as they are; other speeds resample the query
        side of every scale alike; scales longer than the resampled query are left
        out (verification still counts them as part of the hierarchy, see
        :meth:`~mspr_torch.verification.CoarseToFine.forward`), and hypotheses too short
        for the smallest window are left out. With ``hold`` ((Q,) bool, :meth:`stops_to_hold`)
        every hypothesis holds the query still on those frames.
        """
        base = self.scales(embeddings)
        shared = self._shared_distances(embeddings)
        for v in self.speeds:
            if hold is not None:
                held = self.along(embeddings, torch.full((base[0].n_query,), v, dtype=torch.float64), hold)
                if held.scales:
                    yield replace(held, speed=v)
                continue
            if v == 1.0:
                yield SpeedHypothesis(1.0, self._resampled_scales(base, shared, None), self.to_frames)
                continue
            steps = query_steps(base[0].n_query, v)
            scales = self._resampled_scales(base, shared, steps.frames.to(self.device))
            if scales:
                yield SpeedHypothesis(v, scales, _composed(self.to_frames, steps, v), steps)

    def along(self, embeddings: str, speed: torch.Tensor, hold: torch.Tensor | None = None) -> SpeedHypothesis:
        """The per-scale inputs with the query resampled along a (Q,) speed profile.

        Only for frames matched as they are (no distance resampling). ``hold``: (Q,) bool
        frames where the query stands still (:meth:`stops_to_hold`); they report speed 0.
        """
        if self.resampled is not None:
            raise ValueError("a speed profile applies to frames matched as they are, not to distance steps")
        steps = query_steps_along(speed, hold)
        if hold is not None:
            speed = torch.where(hold.cpu(), 0.0, speed.double().cpu())
        base = self.scales(embeddings)
        scales = self._resampled_scales(base, self._shared_distances(embeddings), steps.frames.to(self.device))
        return SpeedHypothesis(float("nan"), scales, _composed(self.to_frames, steps, speed), steps)

    def stops_to_hold(self, answers: torch.Tensor) -> torch.Tensor | None:
        """(Q,) bool, the query's stops to hold, given (Q,) answers so far; None: none to hold."""
        if self.stationary is None:  # also on distance steps: build_inputs finds no stops there
            return None
        hold = stops_to_hold(self.stationary[0], self.stationary[1], answers)
        return hold if bool(hold.any()) else None

    @staticmethod
    def _resampled_scales(
        base: tuple[ScaleEmbeddings, ...], shared: tuple[torch.Tensor, ...] | None, at: torch.Tensor | None
    ) -> tuple[ScaleEmbeddings | ScaleDistances, ...]:
        """Each scale that fits with its query shown at steps ``at`` (None: as it is)."""
        if shared is None:
            if at is None:
                return base
            return tuple(ScaleEmbeddings(s.size, s.query[:, at], s.ref) for s in base if s.size <= at.numel())
        n = base[0].n_query if at is None else at.numel()
        return tuple(ScaleDistances(s.size, d, at) for s, d in zip(base, shared) if s.size <= n)

    def _shared_distances(self, embeddings: str) -> tuple[torch.Tensor, ...] | None:
        """Per scale its (M, Q, R) frame distances, computed once for all speed hypotheses.

        Every hypothesis shows the query's frames in another order (repeated, skipped),
        so their distance rows are rows of one matrix per head. Held only when all
        scales' matrices fit in ``speed.shared_distances_gb`` (embeddings shared by
        several scales, as the PCA features of the Euclidean metric, count once);
        None otherwise (each hypothesis then computes its own rows).
        """
        if self.speed is None or self.speed.shared_distances_gb <= 0:
            return None
        if embeddings in self._shared:
            return self._shared[embeddings]
        base = self.scales(embeddings)
        matcher = self.matcher.equal_speed()
        keys = [(s.query.data_ptr(), s.ref.data_ptr(), tuple(s.query.shape), tuple(s.ref.shape)) for s in base]
        unique = {k: s for k, s in zip(keys, base)}
        total = sum(s.n_heads * s.n_query * s.n_ref * s.query.element_size() for s in unique.values())
        if total > self.speed.shared_distances_gb * 2**30:
            log.info("speed hypotheses compute their own distances: all scales' matrices need %.1f GiB "
                     "(speed_search.shared_distances_gb=%g)", total / 2**30, self.speed.shared_distances_gb)
            self._shared[embeddings] = None
            return None
        with torch.inference_mode():
            dist = {k: matcher.frame_distances(s, s.query) for k, s in unique.items()}
        out = tuple(dist[k] for k in keys)
        self._shared[embeddings] = out
        return out

    def scales(self, embeddings: str) -> tuple[ScaleEmbeddings, ...]:
        """The per-scale inputs of ``embeddings``: "learned" or "euclidean"."""
        if embeddings == "learned":
            return self.learned
        if embeddings == "euclidean":
            return self.euclidean
        raise ValueError(f"embeddings must be 'learned' or 'euclidean', got {embeddings!r}")


@dataclass(frozen=True)
class SpeedHypothesis:
    """One speed hypothesis of a sequence method.

    Attributes:
        speed: v, reference frames (or distance steps) per query frame (or step).
        scales: per scale that fits, its inputs with the query resampled under v
            (ScaleEmbeddings, or ScaleDistances showing rows of the shared distances).
        to_frames: Match over the resampled query -> Match over the Q query frames,
            carrying the speed.
        steps: the query resampling (None at equal speed: the frames as they are).
    """

    speed: float
    scales: tuple[ScaleEmbeddings | ScaleDistances, ...]
    to_frames: Callable[[Match], Match]
    steps: ResampledTraverse | None = None

    def per_step(self, per_frame: torch.Tensor) -> torch.Tensor:
        """(Q,) values per query frame -> (Q',) per step of this hypothesis."""
        return per_frame if self.steps is None else per_frame[self.steps.frames.to(per_frame.device)]


def _composed(to_frames: Callable[[Match], Match], steps: ResampledTraverse, speed: float | torch.Tensor):
    def mapped(match: Match) -> Match:
        return to_frames(steps_to_frames(match, steps, speed))

    return mapped


def build_inputs(
    pair: RoutePair,
    reference: torch.Tensor,
    query: torch.Tensor,
    bank: HeadBank,
    matcher: SequenceMatcher,
    device: torch.device,
    *,
    centring: str = "causal",
    centring_warmup_frames: float = 0.0,
    resample_step_m: float | str | None = "auto",
    scale_unit: str = "frames",
    speed_search: SpeedSearch | None = None,
    reference_views: torch.Tensor | None = None,
) -> MethodInputs:
    """Move features and heads to ``device``, centre, resample and embed every scale.

    Args:
        pair: the route pair.
        reference: (R, P) PCA features of the reference. query: (Q, P) of the query.
        bank: the trained heads.
        matcher: the sequence matcher (``conf/matching``).
        device: where matching runs.
        centring: "causal" (each query frame minus the running mean of the frames up
            to it), "offline" (minus the whole query's mean) or "none"; the reference
            is centred on its own mean unless "none" (:mod:`mspr_torch.matching.centring`).
        centring_warmup_frames: the causal running mean's prior weight in frames.
        resample_step_m: distance step of the resampling: "auto" (median reference
            step), metres, or None (off).
        scale_unit: "frames" or "metres", the unit of the bank's scale sizes.
        speed_search: the speed hypotheses to try (None: equal speed only).
        reference_views: (V, R, P) PCA features of the reference under other conditions
            (see :class:`MethodInputs`); each view is centred on its own mean when the
            reference is centred.

    Returns:
        The MethodInputs.

    Raises:
        ValueError: a traverse's features are not (N, P) with one row per frame, or hold
            NaN or inf (the traverse and its first bad frame named); no scale's window fits
            in the traverses.
    """
    # Checked before centring: a traverse's mean would spread one NaN frame to all of them.
    for role, route, feats in (("reference", pair.reference, reference), ("query", pair.query, query)):
        _check_traverse_features(role, route.name, len(route), feats)
    raw_query, raw_reference = query, reference  # stops are found on the features as extracted
    reference, query = reference.to(device), query.to(device)
    bank = bank.to(device).eval()
    query, reference = centre_pair(query, reference, centring, centring_warmup_frames)
    if reference_views is not None:
        reference_views = reference_views.to(device)
        if centring != "none":  # reference-side data: its own whole mean is fair to use
            reference_views = reference_views - reference_views.mean(1, keepdim=True)
    # offline: the whole query is known, its frames may take their nearest step (even a later frame)
    resampled = _resampling(pair, resample_step_m, causal_query=centring != "offline")
    if resampled is not None:
        q_seq, r_seq = query[resampled[0].frames.to(device)], reference[resampled[1].frames.to(device)]
        log.info("sequence matching on %d x %d distance steps of %.2f m",
                 len(q_seq), len(r_seq), resampled[0].step_m)
    else:
        q_seq, r_seq = query, reference
    sizes = _window_lengths(bank, resampled, pair, scale_unit)
    fits = [s for s in sizes if s <= min(len(q_seq), len(r_seq))]
    if resampled is None:
        lengths = f"{len(q_seq)} query, {len(r_seq)} reference frames"
    else:  # name both counts: a slow query has many frames but few distance steps
        lengths = (f"{len(q_seq)} query, {len(r_seq)} reference distance steps of "
                   f"{resampled[0].step_m:.2f} m, from {len(pair.query)} and {len(pair.reference)} frames")
    if len(fits) < len(sizes):
        log.warning("windows %s are longer than a traverse (%s) and are skipped",
                    sorted(set(sizes) - set(fits)), lengths)
    if not fits:
        raise ValueError(
            f"every scale window {sizes} is longer than the traverses ({lengths}); use smaller scales"
        )
    with torch.inference_mode():
        learned = tuple(
            ScaleEmbeddings(w, bank.embed_scale(q_seq, s), bank.embed_scale(r_seq, s))
            for s, w in zip([s.size for s in bank.scales], sizes) if w in fits
        )
    euclidean = tuple(ScaleEmbeddings(s.size, q_seq, r_seq) for s in learned)
    active = None
    if speed_search is not None and speed_search.active(resampled is not None):
        if not speed_search.active(resampled is not None, len(q_seq), max(fits)):
            log.info("speed search off: %d query frames are too few for speeds down to %.2f with %d-frame "
                     "windows (speed_search.min_windows=%g; when=always forces it)",
                     len(q_seq), min(speed_search.speeds), max(fits), speed_search.min_windows)
        else:
            active = speed_search
            short = speed_search.check_fits(len(q_seq), fits)
            if short:
                log.warning("under speeds %s the query is shorter than the longest window (%d): "
                            "those hypotheses use the scales that fit", [round(v, 2) for v in short], max(fits))
            log.info("speed hypotheses %s (reference frames per query frame)",
                     ", ".join(f"{v:.2f}" for v in speed_search.speeds))
    stationary = None
    if active is not None and resampled is None and active.stationary_ratio > 0:
        stationary = (stationary_frames(raw_query, active.stationary_ratio, active.stationary_window),
                      stationary_frames(raw_reference, active.stationary_ratio, active.stationary_window))
        log.info("stops: %d query and %d reference frames repeat the previous one",
                 int(stationary[0].sum()), int(stationary[1].sum()))
    return MethodInputs(pair, query, reference, bank, matcher, learned, euclidean, resampled, device, active,
                        reference_views, stationary)


def _check_traverse_features(role: str, name: str, n_frames: int, feats: torch.Tensor) -> None:
    """ValueError unless ``feats`` are (n_frames, P) finite floats, naming the traverse."""
    what = f"{role} features of traverse {name!r}"
    check_finite_frames(what, feats)
    if feats.ndim != 2 or feats.shape[0] != n_frames:
        raise ValueError(f"{what} must be ({n_frames}, P), one row per frame, got {tuple(feats.shape)}")


def _window_lengths(
    bank: HeadBank, resampled: tuple[ResampledTraverse, ResampledTraverse] | None,
    pair: RoutePair, scale_unit: str,
) -> list[int]:
    """Sequence window length (frames or distance steps) of each scale of the bank."""
    sizes = [s.size for s in bank.scales]
    if scale_unit != "metres":
        return [int(s) for s in sizes]
    if resampled is not None:
        step = resampled[1].step_m
    else:
        dist = pair.reference.distance_along_m()
        step = float(np.median(np.diff(dist)))
    return [max(1, int(round(s / step))) for s in sizes]


def _resampling(
    pair: RoutePair, step_m: float | str | None, causal_query: bool = True
) -> tuple[ResampledTraverse, ResampledTraverse] | None:
    if step_m in (None, False, "none", "off"):
        return None
    d_ref, d_qry = pair.reference.distance_along_m(), pair.query.distance_along_m()
    if d_ref is None or d_qry is None:
        if step_m != "auto":
            log.warning("resample_step_m=%s but a traverse has no distance; matching frames as they are", step_m)
        return None
    if step_m == "auto":
        step_m = float(np.median(np.diff(d_ref)))
        if not step_m > 0:
            return None
    return (resample_by_distance(d_qry, float(step_m), causal=causal_query),
            resample_by_distance(d_ref, float(step_m)))
