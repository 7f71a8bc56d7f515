"""Each scale alone (Chen et al. 2016, Algorithm 1), and the oracle-chosen window."""

from __future__ import annotations

from mspr_torch.matching import best_per_frame
from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput, MethodResult, OracleChoice


class SingleScales(Method):
    """Sequence matching at every scale on its own.

    Results: ``<name>_s<S>`` for each scale S (metrics.json only), ``<name>`` (the
    smallest scale) and ``<name>_best``: the scale with the highest AUC on the
    query's ground truth, an oracle choice no deployed system could make.

    Args:
        embeddings: "learned" (the heads) or "euclidean" (PCA features).
    """

    def __init__(self, *, embeddings: str = "learned") -> None:
        if embeddings not in ("learned", "euclidean"):
            raise ValueError(f"embeddings must be 'learned' or 'euclidean', got {embeddings!r}")
        self.embeddings = embeddings

    def run(self, name: str, inputs: MethodInputs) -> MethodOutput:
        # With speed hypotheses each one is matched at equal speed; otherwise the
        # matcher's own straight-line speed search (``matching.speeds``) applies.
        matcher = inputs.matcher.equal_speed() if inputs.speed_search else inputs.matcher
        per_size: dict[int, list] = {}
        for hyp in inputs.hypotheses(self.embeddings):
            for scale in hyp.scales:
                per_size.setdefault(scale.size, []).append(hyp.to_frames(matcher(scale).match))
        results, per_scale = [], []
        for k, (size, matches) in enumerate(per_size.items()):
            match = best_per_frame(matches, inputs.speed_smoothing)[0].cpu() if inputs.speed_search else matches[0].cpu()
            extra = {"window_length": size}
            results.append(MethodResult(f"{name}_s{size}", match, extra, headline=False))
            per_scale.append(f"{name}_s{size}")
            if k == 0:
                results.append(MethodResult(name, match, extra))
        return MethodOutput(tuple(results), (OracleChoice(f"{name}_best", tuple(per_scale)),))
