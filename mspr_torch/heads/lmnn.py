"""Large-margin nearest-neighbour loss (Weinberger, Blitzer & Saul 2005).

For every anchor frame i with target neighbours j (its k nearest frames of the
same place field, fixed once in the input space) and every impostor l (a frame
of another field):

    loss_i = (1 - mu) * sum_j d(i, j)  +  mu * sum_j sum_l [margin + d(i, j) - d(i, l)]_+

with d the squared distance between embeddings. This is the objective of the
LMNN paper, pull weighted by (1 - mu) and push by mu (``push_weight``), summed
over targets and impostors, and then **averaged over anchor frames** (divided by
the number of anchors, including anchors without targets) so that its size does
not depend on the batch size. With several heads (H, N, E) the per-head losses
are averaged over heads.

Impostors are either every differently-labelled frame (dense search on the current
metric) or an active set of candidates searched now and then
(:mod:`.neighbours`, which states when the two agree exactly); value and gradient
come from :mod:`.lmnn_gradients` in one pass, without an autograd graph over pairs.
"""

from __future__ import annotations

import torch
from torch import nn

from mspr_torch.heads.lmnn_function import LMNNFunction
from mspr_torch.heads.lmnn_gradients import LMNNObjective
from mspr_torch.heads.neighbours import (
    DEFAULT_CHUNK_ELEMENTS,
    ImpostorCandidates,
    as_batched,
    select_impostor_candidates,
    select_nearest_impostors,
    select_target_neighbours,
)


class LMNNLoss(nn.Module):
    """LMNN pull/push loss on embeddings with place-field labels.

    The loss defines the objective and how impostors are searched; how often a
    trainer repeats the candidate search is its own business
    (:class:`mspr_torch.training.RefreshSchedule`).

    Args:
        k_targets: target neighbours per frame (used when ``targets`` is not given).
        margin: hinge margin, in squared-distance units.
        push_weight: mu in [0, 1]; pull is weighted by (1 - mu), push by mu.
        max_chunk_elements: size of one (H, A, N) block of the impostor search (and of
            one (H, A, k, K) block of the candidate hinges).
        max_candidates: K, impostor candidates kept per (head, frame) between dense
            searches (see :mod:`mspr_torch.heads.neighbours`); None: every step
            searches densely.
        candidate_slack: relative extra radius of the candidate search: impostors with
            d(i, l) < (1 + slack) (max_j d(i, j) + margin) are kept.
        search: how candidates are searched. ``"radius"``: every impostor within the
            slack radius, up to the cap, with exact counts of the active terms it misses
            (:func:`~mspr_torch.heads.neighbours.select_impostor_candidates`).
            ``"nearest"``: the ``max_candidates`` nearest impostors, one ``topk`` per block,
            optionally among a subset of the frames
            (:func:`~mspr_torch.heads.neighbours.select_nearest_impostors`); many times
            faster when most frames lie within the radius, as at the start of training.
    """

    SEARCHES = ("radius", "nearest")

    def __init__(
        self,
        k_targets: int = 3,
        margin: float = 1.0,
        push_weight: float = 0.5,
        max_chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
        max_candidates: int | None = 64,
        candidate_slack: float = 0.5,
        search: str = "radius",
    ) -> None:
        super().__init__()
        if k_targets < 1:
            raise ValueError(f"k_targets must be >= 1, got {k_targets}")
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        if not 0.0 <= push_weight <= 1.0:
            raise ValueError(f"push_weight must be in [0, 1], got {push_weight}")
        if max_chunk_elements < 1:
            raise ValueError(f"max_chunk_elements must be >= 1, got {max_chunk_elements}")
        if max_candidates is not None and max_candidates < 1:
            raise ValueError(f"max_candidates must be >= 1 or None, got {max_candidates}")
        if candidate_slack < 0:
            raise ValueError(f"candidate_slack must be >= 0, got {candidate_slack}")
        if search not in self.SEARCHES:
            raise ValueError(f"search must be one of {self.SEARCHES}, got {search!r}")
        if search == "nearest" and max_candidates is None:
            raise ValueError("search='nearest' needs max_candidates (the K nearest impostors kept)")
        self.search = search
        self.k_targets = int(k_targets)
        self.margin = float(margin)
        self.push_weight = float(push_weight)
        self.max_chunk_elements = int(max_chunk_elements)
        self.max_candidates = None if max_candidates is None else int(max_candidates)
        self.candidate_slack = float(candidate_slack)

    @property
    def objective(self) -> LMNNObjective:
        """The margin and weights of the objective."""
        return LMNNObjective(margin=self.margin, push_weight=self.push_weight)

    def find_candidates(
        self,
        emb: torch.Tensor,
        labels: torch.Tensor,
        targets: torch.Tensor,
        previous: torch.Tensor | None = None,
        database: torch.Tensor | None = None,
    ) -> ImpostorCandidates:
        """The impostor candidates of every (head, frame), as ``search`` says.

        Args:
            emb: (H, N, E) embeddings on the current metric.  labels: (H, N) long.
            targets: (H, N, k) long.  previous: (H, N, K') candidates used until now
                (measures how stale they had become: ``n_missed_previous``).
            database: (N,) bool, the frames that may be impostors; None: all. Only the
                nearest search takes it.

        Returns:
            :class:`ImpostorCandidates`; with ``max_candidates=None``, the cap is N
            (every impostor in the radius).
        """
        if self.search == "nearest":
            return select_nearest_impostors(
                emb, labels, targets, self.margin, self.max_candidates, database, self.max_chunk_elements,
                previous=previous,
            )
        if database is not None:
            raise ValueError("an impostor database needs LMNNLoss(search='nearest')")
        cap = emb.shape[-2] if self.max_candidates is None else self.max_candidates
        return select_impostor_candidates(
            emb, labels, targets, self.margin, self.candidate_slack, cap, previous,
            self.max_chunk_elements,
        )

    def forward(
        self,
        emb: torch.Tensor,
        labels: torch.Tensor,
        targets: torch.Tensor | None = None,
        anchors: torch.Tensor | None = None,
        candidates: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The loss of each head, averaged over the anchors, then over the heads.

        Args:
            emb: (H, N, E) embeddings of H heads (or (N, E) for one head).
            labels: (H, N) long place-field labels per head (or (N,) shared).
            targets: (H, N, k) long target neighbours from :func:`select_target_neighbours`
                on the *input* features, -1 padded. None: selected here from
                ``emb.detach()`` (the current metric, which is the input space only
                while the heads are at their Euclidean start).
            anchors: (A,) long frame indices whose terms are summed (a mini-batch of
                anchors against all N frames); None for all frames.
            candidates: (H, N, K) long impostor candidates (``find_candidates(...).index``),
                -1 padded: hinges are evaluated only on these. None: on every frame
                (dense search on the current metric).

        Returns:
            () scalar loss. The (H,) per-head losses it averages are
            :class:`~mspr_torch.heads.lmnn_function.LMNNFunction`'s output.
        """
        emb, labels, targets, _ = as_batched(emb, labels, targets)
        labels = labels.to(emb.device)
        if targets is None:
            targets = torch.stack(
                [
                    select_target_neighbours(e, lab, self.k_targets, self.max_chunk_elements)
                    for e, lab in zip(emb.detach(), labels)
                ]
            )
        targets = targets.to(emb.device)
        h, n = emb.shape[:2]
        if candidates is not None:
            if candidates.ndim == 2:
                candidates = candidates.unsqueeze(0)  # (N, K) -> (1, N, K)
            if candidates.ndim != 3 or tuple(candidates.shape[:2]) != (h, n):
                raise ValueError(
                    f"candidates must be (H, N, K) with (H, N) = ({h}, {n}), got {tuple(candidates.shape)}"
                )
            candidates = candidates.to(emb.device)
        if anchors is None:
            anchors = torch.arange(n, device=emb.device)
        else:
            anchors = anchors.to(emb.device).reshape(-1)
            if anchors.numel() and (anchors.min() < 0 or anchors.max() >= n):
                raise ValueError(f"anchors must index frames 0..{n - 1}")
        # Hinge activity is decided on distances: keep them out of reduced precision.
        with torch.autocast(device_type=emb.device.type, enabled=False):
            work = emb if emb.dtype in (torch.float32, torch.float64) else emb.float()
            per_head = LMNNFunction.apply(
                work, labels, targets, candidates, anchors, self.objective, self.max_chunk_elements
            )  # (H,)
        return per_head.mean()

    def extra_repr(self) -> str:
        return (
            f"k_targets={self.k_targets}, margin={self.margin}, push_weight={self.push_weight}, "
            f"max_candidates={self.max_candidates}, candidate_slack={self.candidate_slack}, "
            f"search={self.search!r}"
        )
