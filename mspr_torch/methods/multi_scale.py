"""Multi-scale sequence matching verified coarse to fine (Chen et al. 2016, §3.6).

Without distance to resample by, the query's speed is unknown: every speed hypothesis
of the inputs is verified with all scales alike, each frame keeps the most confident,
and (when configured) the query is verified once more along the speed profile those
answers trace, and around it (:mod:`mspr_torch.methods.speed_stages`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from mspr_torch.matching import SequenceMatcher, common_scale_counts, pairwise_sq_dist, sequence_cost
from mspr_torch.methods.base import Method
from mspr_torch.methods.inputs import MethodInputs
from mspr_torch.methods.results import MethodOutput, MethodResult, SequencePlotData
from mspr_torch.methods.speed_stages import search_speeds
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
        if self.embeddings == "euclidean" and len(inputs.scales(self.embeddings)) < 2:
            return MethodOutput(())  # one scale without learning is single_scale on PCA
        verifier = self.build_verifier(inputs.matcher)
        # Every scale of a hypothesis sees the query resampled alike: one speed per anchor.
        sizes = [s.size for s in inputs.scales(self.embeddings)]
        stage = search_speeds(
            inputs, self.embeddings,
            verify=lambda hyps, cap, alternative=None: self._verify(verifier, hyps, inputs, sizes, cap, alternative),
            frame_match=lambda hyp, ms: hyp.to_frames(ms.match),
            sizes=sizes,
            relimit=lambda hyp, ms, cap: verifier.with_scale_limit(ms, hyp.scales, hyp.per_step(cap)),
        )
        runs, match, winner, n_runs = stage.runs, stage.match, stage.winner, stage.n_verified
        extra = {"mode": runs[0][1].mode}
        if inputs.speed_search:
            extra["speed_hypotheses"] = n_runs
        plots = None
        if self.cost_matrix_max_elements is not None:
            plots = self._plot_data(inputs, runs, match, winner)
        return MethodOutput((MethodResult(name, match.cpu(), extra, plots=plots),))

    def _verify(
        self,
        verifier: CoarseToFine,
        hyps: list,
        inputs: MethodInputs,
        sizes: list[int],
        scale_limit: torch.Tensor | None = None,
        alternative_limit: int | None = None,
    ) -> list:
        """Verify every hypothesis: one MultiScaleMatch each.

        Every scale of a hypothesis sees the query resampled alike (one speed per
        anchor), and at each frame all hypotheses use the same scales. ``scale_limit``:
        None, or (Q,) long per query frame, the hierarchy there; ``alternative_limit``:
        also answer as the L smallest scales would (both ``CoarseToFine``'s).
        """
        cap = None
        if len(hyps) > 1:
            n_query = inputs.scales(self.embeddings)[0].n_query
            cap = common_scale_counts([h.steps for h in hyps], n_query, sizes, verifier.matcher.anchor)
        return [
            verifier(hyp.scales, hierarchy_sizes=sizes, max_scales=None if cap is None else hyp.per_step(cap),
                     scale_limit=None if scale_limit is None else hyp.per_step(scale_limit),
                     alternative_limit=alternative_limit)
            for hyp in hyps
        ]

    def _plot_data(self, inputs: MethodInputs, runs, match, winner: torch.Tensor) -> SequencePlotData:
        fine = inputs.scales(self.embeddings)[0]
        equal = runs[0][1]  # equal speed (or the profile itself) comes first
        cost = None
        if fine.n_query * fine.n_ref <= int(self.cost_matrix_max_elements):
            cost = sequence_cost(pairwise_sq_dist(fine.query[0], fine.ref[0]), fine.size).cpu()
        finest = equal.per_scale[0]
        finest_index = runs[0][0].to_frames(finest.match).index if inputs.speed_search else finest.match.index
        # with speed search the sequence index space is the query frames themselves
        final = match.index if inputs.speed_search else equal.match.index
        per_scale = {}
        for si, size in enumerate(equal.sizes):
            options = []
            for hyp, ms in runs:
                s = next((p for p in ms.per_scale if p.size == size), None)
                options.append(
                    hyp.to_frames(s.match).index if s is not None
                    else torch.full_like(match.index, -1)
                )
            per_scale[f"s{size}"] = torch.stack(options).gather(0, winner[None]).squeeze(0).cpu()
        return SequencePlotData(
            space=inputs.index_space,
            cost_matrix=cost,
            cost_matrix_matches={
                "multi_scale": final.cpu(),
                f"single scale s{finest.size}": finest_index.cpu(),
            },
            per_scale_index=per_scale,
        )
