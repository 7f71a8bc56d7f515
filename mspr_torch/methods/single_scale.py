"""Each scale alone (Chen et al. 2016, Algorithm 1): the window chosen on the reference, and the oracle's.

``single_scale_selected`` is what a user without the query's ground truth gets: the
window length is chosen by matching the reference's own augmented views (the reference
frames rendered under other conditions, :mod:`mspr_torch.data.augment`) against the
reference, per scale, and keeping the scale whose answers land within
``tolerance_frames`` of the right frame with the highest recall at 100 % precision
(unanswered frames count as missed); ties (within ``tie``) go to the
longer window, the one that averages more frames. ``single_scale_best`` is chosen by
AUC on the query's ground truth: an oracle, labelled as one.
"""

from __future__ import annotations

import torch

from mspr_torch.matching import ScaleEmbeddings, best_per_frame
from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput, MethodResult, OracleChoice


class SingleScales(Method):
    """Sequence matching at every scale on its own.

    Results: ``<name>_s<S>`` for each scale S (metrics.json only), ``<name>`` (the
    smallest scale), ``<name>_selected`` (the scale chosen on the reference's views,
    when the inputs carry them) and ``<name>_best``: the scale with the highest AUC on
    the query's ground truth, an oracle choice no deployed system could make.

    Args:
        embeddings: "learned" (the heads) or "euclidean" (PCA features).
        tolerance_frames: a view's answer is right within this many frames.
        tie: selection scores within this of the best count as ties (longer wins).
    """

    def __init__(self, *, embeddings: str = "learned", tolerance_frames: int = 2, tie: float = 0.005) -> None:
        if embeddings not in ("learned", "euclidean"):
            raise ValueError(f"embeddings must be 'learned' or 'euclidean', got {embeddings!r}")
        self.embeddings = embeddings
        self.tolerance_frames = int(tolerance_frames)
        self.tie = float(tie)

    def run(self, name: str, inputs: MethodInputs) -> MethodOutput:
        # With speed hypotheses each one is matched at equal speed; otherwise the
        # matcher's own straight-line speed search (``matching.speeds``) applies.
        matcher = inputs.matcher.equal_speed() if inputs.speed_search else inputs.matcher
        per_size: dict[int, list] = {}
        for hyp in inputs.hypotheses(self.embeddings):
            for scale in hyp.scales:
                per_size.setdefault(scale.size, []).append(hyp.to_frames(matcher(scale).match))
        results, per_scale, by_size = [], [], {}
        for k, (size, matches) in enumerate(per_size.items()):
            match = best_per_frame(matches, inputs.speed_smoothing)[0].cpu() if inputs.speed_search else matches[0].cpu()
            extra = {"window_length": size}
            by_size[size] = match
            results.append(MethodResult(f"{name}_s{size}", match, extra, headline=False))
            per_scale.append(f"{name}_s{size}")
            if k == 0:
                results.append(MethodResult(name, match, extra))
        scores = {}
        if inputs.reference_views is not None and by_size:
            scores = self.view_scores(inputs, matcher.equal_speed(), list(by_size))
        if scores:
            chosen = self.choose(scores)
            results.append(MethodResult(f"{name}_selected", by_size[chosen], {
                "window_length": chosen, "chosen_on": "reference views",
                "view_recall_at_100p": {f"s{k}": round(v, 4) for k, v in scores.items()},
            }))
        return MethodOutput(tuple(results), (OracleChoice(f"{name}_best", tuple(per_scale)),))

    def view_scores(self, inputs: MethodInputs, matcher, sizes: list[int]) -> dict[int, float]:
        """Per window length, the recall at 100 % precision of its view matches.

        A view frame's answer is right within ``tolerance_frames``. Recall at 100 %
        precision, the headline metric, weighs both ways a window can fail: confident
        wrong answers (short windows) and frames left unanswered (long windows; the
        first S - 1 frames count as missed). Each view is matched as a traverse (frames as they are) against the reference,
        under the scale's heads; a view frame i is right when its answer is within
        ``tolerance_frames`` of i.
        """
        views = inputs.reference_views  # (V, R, P)
        # inputs' scales are the bank's, in order, for the windows that fit
        bank_size = {s.size: b.size for s, b in zip(inputs.scales(self.embeddings), inputs.bank.scales)}
        scores = {}
        for size in sizes:
            if size > views.shape[1]:
                continue
            with torch.inference_mode():
                if self.embeddings == "euclidean":
                    ref, embed = inputs.reference[None], (lambda v: v[None])
                else:  # frame by frame, not on distance steps: the views are frame-aligned
                    ref = inputs.bank.embed_scale(inputs.reference, bank_size[size])
                    embed = (lambda v, b=bank_size[size]: inputs.bank.embed_scale(v, b))
                recalls = []
                for view in views:
                    m = matcher(ScaleEmbeddings(size, embed(view), ref)).match
                    frames = torch.arange(m.index.numel(), device=m.index.device)
                    correct = (m.index >= 0) & ((m.index - frames).abs() <= self.tolerance_frames)
                    recalls.append(recall_at_full_precision(correct, m.cost))
            scores[size] = sum(recalls) / len(recalls)
        return scores

    def choose(self, scores: dict[int, float]) -> int:
        """The window with the best score; ties (within ``tie``) go to the longer one."""
        best = max(scores.values())
        return max(s for s, v in scores.items() if v >= best - self.tie)



def recall_at_full_precision(correct: torch.Tensor, cost: torch.Tensor) -> float:
    """Recall at 100 % precision of one traverse's answers (lower cost = more confident).

    Args:
        correct: (Q,) bool, answered and right. cost: (Q,) costs, +inf where unanswered.

    Returns:
        The share of the Q frames accepted, all right, by the loosest threshold before
        the most confident wrong answer (answers tied with it are excluded too).
    """
    answered = torch.isfinite(cost)
    wrong = answered & ~correct
    limit = cost[wrong].min() if bool(wrong.any()) else torch.tensor(float("inf"), dtype=cost.dtype)
    return float((correct & (cost < limit)).sum()) / max(cost.numel(), 1)
