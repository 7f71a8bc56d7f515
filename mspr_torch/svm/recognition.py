"""Query traverse -> one answer per query index, from every scale's SVM array.

Per-frame scores of each SVM (the ``score`` choice), window scores (``aggregation``),
firing (Eq. 2), the finest scale (Eq. 3), coherence (Eq. 4) and the best match (Eq. 5),
see :mod:`mspr_torch.svm.firing`. Answers are reference indices, so the ground truth
and metrics are those of every other method:

- ``aggregation: mean``: the matched fine segment j; query index t at position
  ``t - start`` of its query segment (``disjoint``: the query segment holding t;
  ``sliding``: the window ``[t - S_1 + 1, t]``) maps to the index at the same position
  of segment j (``starts[j] + position``, at most the segment's last index).
- ``aggregation: aligned``: the matched reference index r is aligned with the window's
  last index t_a; index t of the window's query segment maps to ``r - (t_a - t)``.

The confidence (summed firing, up to the number of scales) becomes the cost ``-confidence``;
no coherent segment leaves the index unanswered (-1, cost +inf).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mspr_torch.match import Match
from mspr_torch.svm.arrays import SVMArray
from mspr_torch.svm.firing import best_match, normalise_firing, to_finest, window_aligned, window_mean
from mspr_torch.svm.segments import QueryWindows, Segments, finest_map
from mspr_torch.svm.settings import SCORES


def frame_scores(array: SVMArray, query: torch.Tensor, score: str) -> torch.Tensor:
    """Per-frame raw scores of every SVM of ``array``.

    Args:
        array: one scale's SVMs. query: (Q, P) query features.
        score: "positive" (max(f, 0)), "decision" (f itself; the window's mean is made
            non-negative after aggregation) or "probability" (Platt p where f > 0, else 0).

    Returns:
        (Q, n) float64.
    """
    f = array.decision(query)
    if score == "positive":
        return f.clamp_min(0)
    if score == "decision":
        return f
    if score == "probability":
        return torch.where(f > 0, array.probability(f), torch.zeros_like(f))
    if score == "relative":
        # fires within one margin unit of the frame's best SVM: an appearance change that
        # lowers every decision value alike leaves it unchanged
        return (1.0 + f - f.max(1, keepdim=True).values).clamp_min(0)
    raise ValueError(f"score must be one of {SCORES}, got {score!r}")


def recognise(
    scores: Sequence[torch.Tensor],
    segments: Sequence[Segments],
    windows: QueryWindows,
    aggregation: str,
    scale_counts: Sequence[int],
    top_k: int = 5,
    finest: str = "copy",
    chunk_anchors: int = 512,
) -> dict[int, Match]:
    """Best coherent match of every query index, using the first n scales for each n.

    Args:
        scores: per scale (Q, n_p) per-frame scores (:func:`frame_scores`), finest first.
        segments: per scale the reference Segments (labels (R,)).
        windows: the query windows (anchors (A,), of_frame (Q,), starts (A,)).
        aggregation: "mean" or "aligned".
        finest: Eq. 3 with "mean": "copy" or "share" (:func:`~mspr_torch.svm.segments.finest_map`).
        scale_counts: the numbers of scales to combine (1: the finest alone).
        top_k: ranked answers kept for recall@K.
        chunk_anchors: anchors per chunk (memory: chunk x R per scale with "aligned").

    Returns:
        Per n, a Match over the Q query indices, indices into the R reference indices.
    """
    if aggregation not in ("mean", "aligned"):
        raise ValueError(f"aggregation must be 'mean' or 'aligned', got {aggregation!r}")
    if len(scores) != len(segments) or not scores:
        raise ValueError(f"need one score matrix per scale, got {len(scores)} for {len(segments)} scales")
    counts = sorted({int(n) for n in scale_counts})
    if not counts or counts[0] < 1 or counts[-1] > len(scores):
        raise ValueError(f"scale_counts must lie in 1..{len(scores)}, got {list(scale_counts)}")
    dev = scores[0].device
    covers = None
    if aggregation == "mean":
        covers = [None] + [finest_map(s, segments[0], finest) for s in segments[1:]]
    parts: dict[int, list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]] = {n: [] for n in counts}
    for anchors in windows.anchors.to(dev).split(chunk_anchors):
        mapped = []
        for p in range(counts[-1]):
            if aggregation == "mean":
                win = window_mean(scores[p], anchors, segments[p].size)
            else:
                win = window_aligned(scores[p], segments[p].labels, anchors, segments[p].size)
            firing = normalise_firing(win.clamp_min(0))  # Eq. 2; "decision" fires on the window's mean
            mapped.append(to_finest(firing, covers[p]) if covers is not None else firing)  # Eq. 3
        for n in counts:
            parts[n].append(best_match(mapped[:n], top_k))  # Eq. 4-5
    return {n: _to_indices([torch.cat(x) for x in zip(*parts[n])], segments[0], windows, aggregation)
            for n in counts}


def _to_indices(best, fine: Segments, windows: QueryWindows, aggregation: str) -> Match:
    """Anchors' matched segments (or aligned indices) -> a Match over every query index."""
    index, conf, ranked = best  # (A,), (A,), (A, K)
    ranked = ranked.clone()
    ranked[:, 0] = index  # Eq. 5's argmax (the first of equal sums) leads the ranking
    dev = index.device
    of = windows.of_frame.to(dev)
    t = torch.arange(of.numel(), device=dev)
    if aggregation == "mean":
        pos = (t - windows.starts.to(dev)[of])[:, None]  # (Q, 1) position in the query segment
        starts, ends = fine.starts.to(dev), fine.ends.to(dev)
        seg = ranked[of]  # (Q, K)
        safe = seg.clamp_min(0)
        frames = torch.minimum(starts[safe] + pos, ends[safe] - 1)
    else:
        back = (windows.anchors.to(dev)[of] - t)[:, None]  # (Q, 1) indices before the anchor
        seg = ranked[of]
        frames = (seg - back).clamp_min(0)
    frames = torch.where(seg >= 0, frames, torch.full_like(frames, -1))
    answered = index[of] >= 0
    cost = torch.where(answered, -conf[of], torch.full_like(conf[of], float("inf")))
    return Match(frames[:, 0].clone(), cost, frames)
