"""The inputs every method shares: the same features, heads, matcher and index space.

When both traverses carry distance (odometry or positions) and a resampling step is
given, sequence matching runs on frames resampled to uniform distance steps (a query
driven at another speed then still lies on the diagonal) and answers map back to the
original frames.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

from mspr_torch.data.route import RoutePair
from mspr_torch.heads import HeadBank
from mspr_torch.match import Match
from mspr_torch.matching import (
    ResampledTraverse,
    ScaleEmbeddings,
    SequenceMatcher,
    center_per_traverse,
    match_to_frames,
    resample_by_distance,
)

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

    @property
    def index_space(self) -> str:
        """The index space of sequence matching: "frames" or "distance steps"."""
        return "frames" if self.resampled is None else "distance steps"

    def to_frames(self, match: Match) -> Match:
        """A Match in the sequence index space, mapped to the original query frames."""
        if self.resampled is None:
            return match
        return match_to_frames(match, self.resampled[0], self.resampled[1])

    def scales(self, embeddings: str) -> tuple[ScaleEmbeddings, ...]:
        """The per-scale inputs of ``embeddings``: "learned" or "euclidean"."""
        if embeddings == "learned":
            return self.learned
        if embeddings == "euclidean":
            return self.euclidean
        raise ValueError(f"embeddings must be 'learned' or 'euclidean', got {embeddings!r}")


def build_inputs(
    pair: RoutePair,
    reference: torch.Tensor,
    query: torch.Tensor,
    bank: HeadBank,
    matcher: SequenceMatcher,
    device: torch.device,
    *,
    center_traverses: bool = True,
    resample_step_m: float | str | None = "auto",
    scale_unit: str = "frames",
) -> MethodInputs:
    """Move features and heads to ``device``, centre, resample and embed every scale.

    Args:
        pair: the route pair.
        reference: (R, P) PCA features of the reference. query: (Q, P) of the query.
        bank: the trained heads.
        matcher: the sequence matcher (``conf/matching``).
        device: where matching runs.
        center_traverses: subtract each traverse's own mean feature.
        resample_step_m: distance step of the resampling: "auto" (median reference
            step), metres, or None (off).
        scale_unit: "frames" or "metres", the unit of the bank's scale sizes.

    Returns:
        The MethodInputs.

    Raises:
        ValueError: when no scale's window fits in the traverses.
    """
    reference, query = reference.to(device), query.to(device)
    bank = bank.to(device).eval()
    if center_traverses:
        query, reference = center_per_traverse(query, reference)
    resampled = _resampling(pair, resample_step_m)
    if resampled is not None:
        q_seq, r_seq = query[resampled[0].frames.to(device)], reference[resampled[1].frames.to(device)]
        log.info("sequence matching on %d x %d distance steps of %.2f m",
                 len(q_seq), len(r_seq), resampled[0].step_m)
    else:
        q_seq, r_seq = query, reference
    sizes = _window_lengths(bank, resampled, pair, scale_unit)
    fits = [s for s in sizes if s <= min(len(q_seq), len(r_seq))]
    if len(fits) < len(sizes):
        log.warning("windows %s are longer than a traverse and are skipped", sorted(set(sizes) - set(fits)))
    if not fits:
        raise ValueError(
            f"every scale window {sizes} is longer than the traverses ({len(q_seq)} query, "
            f"{len(r_seq)} reference frames after resampling); use smaller scales"
        )
    with torch.inference_mode():
        learned = tuple(
            ScaleEmbeddings(w, bank.embed_scale(q_seq, s), bank.embed_scale(r_seq, s))
            for s, w in zip([s.size for s in bank.scales], sizes) if w in fits
        )
    euclidean = tuple(ScaleEmbeddings(s.size, q_seq, r_seq) for s in learned)
    return MethodInputs(pair, query, reference, bank, matcher, learned, euclidean, resampled, device)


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
    pair: RoutePair, step_m: float | str | None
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
    return resample_by_distance(d_qry, float(step_m)), resample_by_distance(d_ref, float(step_m))
