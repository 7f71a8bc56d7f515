"""Multi-scale sequence matching verified coarse to fine (Chen et al. 2016, §3.6).

Without distance to resample by, the query's speed is unknown: every speed hypothesis
of the inputs is verified with all scales alike, each frame keeps the most confident,
and (when configured) the query is verified once more along the speed profile those
answers trace, and around it (:mod:`mspr_torch.matching.speeds`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from mspr_torch.matching import (
    SequenceMatcher,
    best_per_frame,
    common_scale_counts,
    interpolated_speed,
    pairwise_sq_dist,
    sequence_cost,
    speed_profile,
)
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
        if self.embeddings == "euclidean" and len(inputs.scales(self.embeddings)) < 2:
            return MethodOutput(())  # one scale without learning is single_scale on PCA
        verifier = self.build_verifier(inputs.matcher)
        # Every scale of a hypothesis sees the query resampled alike: one speed per anchor.
        base = inputs.scales(self.embeddings)
        sizes = [s.size for s in base]
        # the alignment's profile resamples frames matched as they are (not distance steps)
        source = inputs.speed.profile if inputs.speed_search and inputs.resampled is None else "grid"
        candidates: list = []
        n_runs = 0
        grid = None
        if source in ("grid", "both"):
            runs, match, winner = self._best_of(verifier, list(inputs.hypotheses(self.embeddings)), inputs, sizes)
            n_runs = len(runs)
            if inputs.speed_search and inputs.speed_profile_frames:
                # where the query stands still alone (placed by the grid's answers): the grid again,
                # those stops held (letting the unheld answers compete brings back their confident
                # false matches after the stop)
                hold = inputs.stops_to_hold(match.index)
                if hold is not None:
                    hyps = list(inputs.hypotheses(self.embeddings, hold))
                    runs, match, winner = self._best_of(verifier, hyps, inputs, sizes)
                    n_runs += len(runs)
                # again along the speed profile the grid found, and around it
                estimate = interpolated_speed([h.to_frames(ms.match) for h, ms in runs], [h.speed for h, _ in runs])
                profile = speed_profile(estimate, inputs.speed_profile_frames, skip=hold)
                candidates += [inputs.along(self.embeddings, profile * f, hold) for f in inputs.refine_factors]
                if inputs.speed.keep_grid:
                    grid = (runs, match, winner)
        if source in ("alignment", "both"):
            # one visual odometer for all scales: the finest scale's frames aligned monotonically
            fine = base[0]
            profile = inputs.speed.alignment.profile(fine.query[0], fine.ref[0])
            candidates += [inputs.along(self.embeddings, profile * f) for f in inputs.speed.alignment.refine_factors]
        if candidates:
            runs, match, winner = self._best_of(verifier, candidates, inputs, sizes)
            n_runs += len(runs)
            if grid is not None:  # the grid's own answers compete with the profile's
                grid_runs, grid_match, grid_winner = grid
                match, pick = best_per_frame([match, grid_match])
                winner = torch.where(pick == 0, winner, grid_winner + len(runs))
                runs = runs + grid_runs
        extra = {"mode": runs[0][1].mode}
        if inputs.speed_search:
            extra["speed_hypotheses"] = n_runs
        plots = None
        if self.cost_matrix_max_elements is not None:
            plots = self._plot_data(inputs, runs, match, winner)
        return MethodOutput((MethodResult(name, match.cpu(), extra, plots=plots),))

    def _best_of(self, verifier: CoarseToFine, hyps: list, inputs: MethodInputs, sizes: list[int]):
        """Verify every hypothesis and keep, per query frame, the most confident answer.

        Every scale of a hypothesis sees the query resampled alike (one speed per
        anchor), and at each frame all hypotheses use the same scales.
        """
        cap = None
        if len(hyps) > 1:
            n_query = inputs.scales(self.embeddings)[0].n_query
            cap = common_scale_counts([h.steps for h in hyps], n_query, sizes, verifier.matcher.anchor)
        runs = [
            (hyp, verifier(hyp.scales, hierarchy_sizes=sizes,
                           max_scales=None if cap is None else hyp.per_step(cap)))
            for hyp in hyps
        ]
        match, winner = best_per_frame([h.to_frames(ms.match) for h, ms in runs], inputs.speed_smoothing)
        return runs, match, winner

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
