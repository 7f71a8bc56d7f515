"""The firing matrices of the SVM arrays and their cross-scale coherence (Chen et al. 2014).

For query window i and reference segment j of scale p:

- Eq. 2, firing: M_p(i, j) = m_p(i, j) / sum_j m_p(i, j), where m_p(i, j) >= 0 is
  SVM j's score of window i (a non-firing SVM, negative decision value, scores 0);
  a row where nothing fires stays zero.
- Eq. 3, to the finest scale: M'_p = M_p W_p, W_p the (n_p, n_1) cover of the finest
  segments by scale p's (:func:`~mspr_torch.svm.segments.finest_map`).
- Eq. 4, coherence: C(i, j) = 1 when M'_p(i, j) > 0 at every scale p.
- Eq. 5, best match: argmax over coherent j of sum_p M'_p(i, j), whose value is the
  confidence; no coherent j means no answer.

A window's score m_p(i, j) comes from its frames' per-frame scores in one of two ways:
"mean" (the paper: the window's frames consolidated into one vector over segments) or
"aligned" (hypothesis r, the reference frame aligned with the window's last frame; each
window frame t - u is scored by the SVM of the segment holding r - u, so a window that
straddles a segment boundary is read at the boundary's frame; the "segments" of Eq. 2-5
are then the reference frames).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def window_mean(frame_scores: torch.Tensor, anchors: torch.Tensor, length: int) -> torch.Tensor:
    """Mean per-frame score over each window of ``length`` frames ending at an anchor.

    Windows that would start before frame 0 use the frames there are.

    Args:
        frame_scores: (Q, n) per-frame scores. anchors: (A,) long last frame of each window.
        length: S, window length.

    Returns:
        (A, n) window scores.
    """
    csum = torch.cat([frame_scores.new_zeros(1, frame_scores.shape[1]), frame_scores.cumsum(0)])  # (Q+1, n)
    a = anchors.to(frame_scores.device)
    lo = (a - int(length) + 1).clamp_min(0)
    return (csum[a + 1] - csum[lo]) / (a + 1 - lo).to(frame_scores.dtype)[:, None]


def window_aligned(
    frame_scores: torch.Tensor, labels: torch.Tensor, anchors: torch.Tensor, length: int
) -> torch.Tensor:
    """Each window read along the diagonal: frame t - u by the SVM of reference frame r - u.

    Args:
        frame_scores: (Q, n) per-frame scores of the scale's n SVMs.
        labels: (R,) long segment of each reference frame.
        anchors: (A,) long last frame t of each window.
        length: S, window length; pairs before frame 0 on either side are left out.

    Returns:
        (A, R) mean over u < min(S, t + 1, r + 1) of frame_scores[t - u, labels[r - u]].
    """
    dev, dtype = frame_scores.device, frame_scores.dtype
    a = anchors.to(dev)
    lab = labels.to(dev)
    n_ref = lab.numel()
    total = torch.zeros(a.numel(), n_ref, dtype=dtype, device=dev)
    count = torch.zeros(a.numel(), n_ref, dtype=dtype, device=dev)
    for u in range(min(int(length), n_ref)):
        rows_ok = a - u >= 0  # (A,)
        cols = lab[: n_ref - u]  # reference frames r = u .. R-1 read segment of r - u
        part = frame_scores[(a - u).clamp_min(0)][:, cols]  # (A, R - u)
        ok = rows_ok[:, None].to(dtype)
        total[:, u:] += part * ok
        count[:, u:] += ok
    return total / count.clamp_min(1)


def normalise_firing(scores: torch.Tensor) -> torch.Tensor:
    """Eq. 2: (A, n) non-negative window scores -> rows summing to one (zero rows stay zero)."""
    if (scores < 0).any():
        raise ValueError("firing scores must be non-negative (non-firing SVMs count 0)")
    total = scores.sum(1, keepdim=True)
    return torch.where(total > 0, scores / total.clamp_min(torch.finfo(scores.dtype).tiny), scores)


def to_finest(firing: torch.Tensor, cover: torch.Tensor | None) -> torch.Tensor:
    """Eq. 3: (A, n_p) firing of scale p -> (A, n_1) on the finest segments (None: finest itself)."""
    return firing if cover is None else firing @ cover.to(firing.device, firing.dtype)


def coherence(mapped: Sequence[torch.Tensor]) -> torch.Tensor:
    """Eq. 4: (A, n_1) bool, True where every scale's mapped firing is positive."""
    out = mapped[0] > 0
    for m in mapped[1:]:
        out = out & (m > 0)
    return out


def best_match(mapped: Sequence[torch.Tensor], top_k: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. 5: the coherent finest segment with the largest summed firing.

    Args:
        mapped: per scale (A, n_1) firing on the finest segments (Eq. 3).
        top_k: how many coherent segments to rank.

    Returns:
        index (A,) long (-1: no coherent segment), confidence (A,) (the summed firing,
        0 where unanswered), ranked (A, top_k) long (-1 padded).
    """
    total = torch.stack(list(mapped)).sum(0)  # (A, n_1)
    ok = coherence(mapped)
    masked = torch.where(ok, total, torch.full_like(total, -1.0))
    k = min(int(top_k), total.shape[1])
    vals, ranked = masked.topk(k, dim=1)
    ranked = torch.where(vals >= 0, ranked, torch.full_like(ranked, -1))
    best = masked.argmax(1)  # the first of equal sums, as a plain loop finds it
    answered = ok.any(1)
    index = torch.where(answered, best, torch.full_like(best, -1))
    conf = torch.where(answered, total.gather(1, best[:, None])[:, 0], torch.zeros_like(total[:, 0]))
    return index, conf, ranked
