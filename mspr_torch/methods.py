"""Every method a run compares, on the same features and the same ground truth.

- ``multi_scale``: the learned heads, verified coarse to fine (``conf/verification``).
- ``multi_scale_paper``: Algorithm 2 of Chen et al. 2016 as written, learned heads.
- ``multi_scale_euclidean``: the default verification on PCA features without learning.
- ``single_scale``: the smallest scale alone (Algorithm 1), learned heads.
- ``single_scale_s<S>``: each scale alone; ``single_scale_best``: the best of them by AUC.
- ``nearest_neighbour``: single-frame nearest neighbour on PCA features;
  ``nearest_neighbour_learned``: on the finest scale's first learned head.
- ``seqslam``: SeqSLAM on its own preprocessed images (``conf/baselines``).

When both traverses carry distance (odometry or positions) and
``pipeline.resample_step_m`` is set, sequence matching runs on frames resampled to
uniform distance steps (so a query driven at another speed still lies on the
diagonal), and answers map back to the original frames.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from mspr_torch.baselines import nearest_neighbour
from mspr_torch.data.route import RoutePair
from mspr_torch.eval.curves import ErrorRecallCurve, PRCurve
from mspr_torch.eval.metrics import MethodMetrics, error_recall, evaluate_match, pr_curve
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
from mspr_torch.verification import CoarseToFine, MultiScaleMatch

log = logging.getLogger(__name__)


@dataclass
class MethodSuite:
    """Results of every method of one run.

    Attributes:
        matches: per method its Match over the Q original query frames.
        metrics: per method its MethodMetrics.
        curves: per method its PR curve.
        error_curves: per method its error-recall curve.
        extra: per method extra metrics.json keys (e.g. ``window_length``).
        multi_scale: the MultiScaleMatch of ``multi_scale`` (per-scale hypotheses,
            in matching index space) for plots; ``per_scale_index`` the same mapped to
            original frames.
        fine_cost: (Q', R') smallest-scale sequence cost of the first head, for plots
            (None when too large); ``index_space`` says if it is in resampled steps.
        resampled: the two ResampledTraverse objects, or None.
    """

    matches: dict[str, Match] = field(default_factory=dict)
    metrics: dict[str, MethodMetrics] = field(default_factory=dict)
    curves: dict[str, PRCurve] = field(default_factory=dict)
    error_curves: dict[str, ErrorRecallCurve] = field(default_factory=dict)
    extra: dict[str, dict] = field(default_factory=dict)
    multi_scale: MultiScaleMatch | None = None
    per_scale_index: dict[str, torch.Tensor] = field(default_factory=dict)
    fine_cost: torch.Tensor | None = None
    resampled: tuple[ResampledTraverse, ResampledTraverse] | None = None

    def add(self, name: str, match: Match, pair: RoutePair, **extra) -> None:
        match = match.cpu()
        pos = _positions(pair)
        self.matches[name] = match
        self.metrics[name] = evaluate_match(match, pair.ground_truth, **pos)
        self.curves[name] = pr_curve(match, pair.ground_truth)
        self.error_curves[name] = error_recall(match, pair.ground_truth, **pos)
        if extra:
            self.extra[name] = extra

    def alias(self, name: str, source: str) -> None:
        """Record method ``source``'s results again under ``name`` (e.g. ``single_scale``)."""
        for store in (self.matches, self.metrics, self.curves, self.error_curves):
            store[name] = store[source]
        self.extra[name] = dict(self.extra.get(source, {}))

    def table_rows(self) -> dict[str, dict]:
        """metrics.json ``methods`` block: each method's metrics plus its extra keys."""
        return {k: {**m.to_dict(), **self.extra.get(k, {})} for k, m in self.metrics.items()}


def run_methods(
    cfg: DictConfig,
    pair: RoutePair,
    ref_feats: torch.Tensor,
    qry_feats: torch.Tensor,
    bank: HeadBank,
    device: torch.device,
) -> MethodSuite:
    """Match the query traverse with every method and evaluate each.

    Args:
        cfg: the run config (``matching``, ``verification``, ``baselines``, ``pipeline``).
        pair: the route pair (ground truth, positions, images for SeqSLAM).
        ref_feats: (R, P) PCA features of the reference. qry_feats: (Q, P) of the query.
        bank: the trained heads.
        device: where matching runs.

    Returns:
        The MethodSuite.
    """
    pipe = cfg.pipeline
    ref_feats, qry_feats = ref_feats.to(device), qry_feats.to(device)
    bank = bank.to(device).eval()
    if pipe.center_per_traverse:
        qry_feats, ref_feats = center_per_traverse(qry_feats, ref_feats)
    suite = MethodSuite()

    resampled = _resampling(pair, pipe.resample_step_m)
    suite.resampled = resampled
    if resampled is not None:
        q_seq, r_seq = qry_feats[resampled[0].frames.to(device)], ref_feats[resampled[1].frames.to(device)]
        log.info("sequence matching on %d x %d distance steps of %.2f m",
                 len(q_seq), len(r_seq), resampled[0].step_m)
    else:
        q_seq, r_seq = qry_feats, ref_feats

    def to_frames(match: Match) -> Match:
        return match if resampled is None else match_to_frames(match, resampled[0], resampled[1])

    matcher: SequenceMatcher = instantiate(cfg.matching)
    sizes = _window_lengths(cfg, bank, resampled, pair)
    fits = [s for s in sizes if s <= min(len(q_seq), len(r_seq))]
    if len(fits) < len(sizes):
        log.warning("windows %s are longer than a traverse and are skipped", sorted(set(sizes) - set(fits)))
    if not fits:
        raise ValueError(
            f"every scale window {sizes} is longer than the traverses ({len(q_seq)} query, "
            f"{len(r_seq)} reference frames after resampling); use smaller scales"
        )
    with torch.inference_mode():
        learned = [
            ScaleEmbeddings(w, bank.embed_scale(q_seq, s), bank.embed_scale(r_seq, s))
            for s, w in zip([s.size for s in bank.scales], sizes) if w in fits
        ]
        euclid = [ScaleEmbeddings(s.size, q_seq, r_seq) for s in learned]

        verifier: CoarseToFine = instantiate(cfg.verification, matcher=_equal_speed(matcher))
        ms = verifier(learned)
        suite.multi_scale = ms
        suite.add("multi_scale", to_frames(ms.match), pair, mode=ms.mode)
        suite.per_scale_index = {f"s{s.size}": to_frames(s.match).index.cpu() for s in ms.per_scale}

        paper = CoarseToFine(mode="paper", fine_margin=0, partial=False, matcher=_equal_speed(matcher))
        suite.add("multi_scale_paper", to_frames(paper(learned).match), pair, mode="paper")
        if len(learned) > 1:
            suite.add("multi_scale_euclidean", to_frames(verifier(euclid).match), pair, mode=ms.mode)

        best_name, best_auc = None, -1.0
        for k, scale in enumerate(learned):
            name = f"single_scale_s{scale.size}"
            suite.add(name, to_frames(matcher(scale).match), pair, window_length=scale.size)
            if k == 0:
                suite.alias("single_scale", name)
            if suite.metrics[name].auc > best_auc:
                best_name, best_auc = name, suite.metrics[name].auc
        suite.alias("single_scale_best", best_name)

        suite.add("nearest_neighbour", nearest_neighbour(qry_feats, ref_feats, k=5), pair)
        finest = bank.embed_head(qry_feats, bank.keys[0]), bank.embed_head(ref_feats, bank.keys[0])
        suite.add("nearest_neighbour_learned", nearest_neighbour(*finest, k=5), pair,
                  head=bank.keys[0])

        fine = learned[0]
        if fine.n_query * fine.n_ref <= int(cfg.eval.get("max_cost_matrix_elements", 25_000_000)):
            from mspr_torch.matching import pairwise_sq_dist, sequence_cost

            suite.fine_cost = sequence_cost(pairwise_sq_dist(fine.query[0], fine.ref[0]), fine.size).cpu()

    if cfg.get("baselines") is not None and cfg.baselines.get("_target_"):
        seqslam = instantiate(cfg.baselines)
        suite.add("seqslam", seqslam.match_routes(pair.reference, pair.query, device=device), pair)
    return suite


def _equal_speed(matcher: SequenceMatcher) -> SequenceMatcher:
    """The same matcher without speed search (coarse-to-fine needs equal speed)."""
    if matcher.speeds is None:
        return matcher
    return SequenceMatcher(
        stride=matcher.stride, anchor=matcher.anchor, zscore_rows=matcher.zscore_rows,
        local_contrast_window=matcher.local_contrast_window, chunk_rows=matcher.chunk_rows,
        top_k=matcher.top_k,
    )


def _window_lengths(cfg: DictConfig, bank: HeadBank, resampled, pair: RoutePair) -> list[int]:
    """Sequence window length (frames or distance steps) of each scale of the bank."""
    sizes = [s.size for s in bank.scales]
    if cfg.scales.unit != "metres":
        return [int(s) for s in sizes]
    if resampled is not None:
        step = resampled[1].step_m
    else:
        dist = pair.reference.distance_along_m()
        step = float(np.median(np.diff(dist)))
    return [max(1, int(round(s / step))) for s in sizes]


def _resampling(pair: RoutePair, step_m) -> tuple[ResampledTraverse, ResampledTraverse] | None:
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


def _positions(pair: RoutePair) -> dict:
    if pair.query.positions_m is not None and pair.reference.positions_m is not None:
        return {"query_positions_m": pair.query.positions_m, "reference_positions_m": pair.reference.positions_m}
    return {}
