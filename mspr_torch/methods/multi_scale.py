"""Multi-scale sequence matching verified coarse to fine (Chen et al. 2016, §3.6)."""

from __future__ import annotations

from collections.abc import Callable


from mspr_torch.matching import SequenceMatcher, pairwise_sq_dist, sequence_cost
from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput, MethodResult, SequencePlotData
from mspr_torch.verification import CoarseToFine


class MultiScale(Method):
    """Every scale's sequence hypotheses, verified by a :class:`CoarseToFine`.

    Args:
        verifier: ``matcher -> CoarseToFine`` (a ``_partial_`` node of
            ``conf/verification``); it gets the run's matcher without speed search.
        embeddings: "learned" (the heads) or "euclidean" (PCA features, no learning).
        cost_matrix_max_elements: keep the smallest scale's (Q', R') sequence cost
            matrix for the plots when it has at most this many elements; None: no
            plot data.
    """

    def __init__(
        self,
        *,
        verifier: Callable[..., CoarseToFine],
        embeddings: str = "learned",
        cost_matrix_max_elements: int | None = None,
    ) -> None:
        if embeddings not in ("learned", "euclidean"):
            raise ValueError(f"embeddings must be 'learned' or 'euclidean', got {embeddings!r}")
        self.verifier = verifier
        self.embeddings = embeddings
        self.cost_matrix_max_elements = cost_matrix_max_elements

    def build_verifier(self, matcher: SequenceMatcher) -> CoarseToFine:
        """The verifier, on the run's matcher without speed search."""
        verifier = self.verifier(matcher=matcher.equal_speed())
        if not isinstance(verifier, CoarseToFine):
            raise TypeError(f"verifier must build a CoarseToFine, got {type(verifier).__name__}")
        return verifier

    def run(self, name: str, inputs: MethodInputs) -> MethodOutput:
        scales = inputs.scales(self.embeddings)
        if self.embeddings == "euclidean" and len(scales) < 2:
            return MethodOutput(())  # one scale without learning is single_scale on PCA
        ms = self.build_verifier(inputs.matcher)(scales)
        plots = None
        if self.cost_matrix_max_elements is not None:
            plots = self._plot_data(inputs, ms)
        result = MethodResult(name, inputs.to_frames(ms.match).cpu(), {"mode": ms.mode}, plots=plots)
        return MethodOutput((result,))

    def _plot_data(self, inputs: MethodInputs, ms) -> SequencePlotData:
        fine = inputs.scales(self.embeddings)[0]
        cost = None
        if fine.n_query * fine.n_ref <= int(self.cost_matrix_max_elements):
            cost = sequence_cost(pairwise_sq_dist(fine.query[0], fine.ref[0]), fine.size).cpu()
        finest = ms.per_scale[0]
        return SequencePlotData(
            space=inputs.index_space,
            cost_matrix=cost,
            cost_matrix_matches={
                "multi_scale": ms.match.index.cpu(),
                f"single scale s{finest.size}": finest.match.index.cpu(),
            },
            per_scale_index={
                f"s{s.size}": inputs.to_frames(s.match).index.cpu() for s in ms.per_scale
            },
        )


__all__ = ["MultiScale"]
