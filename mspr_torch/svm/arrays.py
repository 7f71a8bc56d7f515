"""One scale's array of RBF SVMs as plain tensors, and its decision function in torch.

A trained :class:`sklearn.svm.SVC` is kept as its support vectors, dual coefficients,
intercept and kernel width, so an array is data: it goes into the run checkpoint
(read with ``weights_only=True``) and is evaluated on any device without scikit-learn.
For SVM j with support vectors s_i and dual coefficients a_i (y_i alpha_i),

    f_j(x) = sum_i a_i exp(-gamma_j ||x - s_i||^2) + b_j,

the value ``SVC.decision_function`` gives (positive: x is in segment j).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import torch

#: Version of the stored layout; another one is retrained, not misread.
STATE_FORMAT = 1


@dataclass(frozen=True, eq=False)
class SVMArray:
    """The SVMs of one scale, one per reference segment.

    Attributes:
        support: (N_sv, P) support vectors of all SVMs, SVM by SVM.
        dual: (N_sv,) dual coefficients y_i alpha_i.
        owner: (N_sv,) long, the SVM each support vector belongs to.
        intercept: (n,) b_j. gamma: (n,) kernel width of each SVM.
        prob_a, prob_b: (n,) Platt scaling p = 1 / (1 + exp(A f + B)), or None.
        c: the soft margin C the array was trained with.
        gamma_multiple: gamma as a multiple of 1 / (P var(features)).
        cv_accuracy: held-out segment accuracy of the chosen (C, gamma), NaN without CV.
    """

    support: torch.Tensor
    dual: torch.Tensor
    owner: torch.Tensor
    intercept: torch.Tensor
    gamma: torch.Tensor
    prob_a: torch.Tensor | None = None
    prob_b: torch.Tensor | None = None
    c: float = 1.0
    gamma_multiple: float = 1.0
    cv_accuracy: float = float("nan")

    @property
    def n_svms(self) -> int:
        return int(self.intercept.numel())

    @property
    def in_dim(self) -> int:
        return int(self.support.shape[1])

    def decision(self, x: torch.Tensor, chunk_rows: int = 1024) -> torch.Tensor:
        """Decision values of every SVM for every row of ``x``.

        Neighbouring SVMs share most support vectors (with ``negatives: adjacent`` a frame
        serves about ten of them), so the kernel is evaluated once per distinct support
        vector and kernel width, and each SVM's sum is a product with its (distinct
        vectors, n) dual coefficients: ten times fewer exponentials than one per stored
        vector. The coefficients are nonzero in a band (an SVM's vectors come from the
        segments near its own), so the product runs over blocks of consecutive SVMs, each
        on the contiguous range of vectors it uses (:func:`_coefficient_blocks`).

        Args:
            x: (Q, P) features; computed in float64 on ``x``'s device.
            chunk_rows: rows per chunk (memory: chunk_rows x distinct support vectors).

        Returns:
            (Q, n) float64 f_j(x_q).
        """
        if x.ndim != 2 or x.shape[1] != self.in_dim:
            raise ValueError(f"SVMArray.decision: x must be (Q, {self.in_dim}), got {tuple(x.shape)}")
        dev = x.device
        groups = [(g, sv.to(dev), (sv * sv).sum(1).to(dev), coef.to(dev), blocks)
                  for g, sv, coef, blocks in self._kernel_groups]
        f = torch.zeros(x.shape[0], self.n_svms, dtype=torch.float64, device=dev)
        for start in range(0, x.shape[0], chunk_rows):
            x_chunk = x[start : start + chunk_rows].to(torch.float64)
            x_sq = (x_chunk * x_chunk).sum(1, keepdim=True)
            f_chunk = f[start : start + chunk_rows]
            for gamma, sv, sv_sq, coef, blocks in groups:
                d2 = (x_sq + sv_sq[None] - 2.0 * x_chunk @ sv.T).clamp_min(0)  # (q, U)
                kernel = torch.exp(-gamma * d2)
                for j0, j1, lo, hi in blocks:  # (q, hi - lo) @ (hi - lo, j1 - j0)
                    f_chunk[:, j0:j1] += kernel[:, lo:hi] @ coef[lo:hi, j0:j1]
        return f + self.intercept.to(dev, torch.float64)[None]

    @cached_property
    def _kernel_groups(self) -> list[tuple[float, torch.Tensor, torch.Tensor, list[tuple[int, int, int, int]]]]:
        """Per distinct kernel width: (gamma, (U, P) distinct support vectors, (U, n) dual
        coefficients, blocks), the vectors ordered by the first SVM they serve, and blocks
        as :func:`_coefficient_blocks` gives them."""
        sv = self.support.to(torch.float64)
        gamma = self.gamma.to(torch.float64)[self.owner]  # (N_sv,)
        groups = []
        for g in torch.unique(gamma).tolist():
            keep = (gamma == g).nonzero().squeeze(1)
            distinct, inverse = torch.unique(sv[keep], dim=0, return_inverse=True)
            # first SVM of each distinct vector: sorting by it makes each SVM's vectors a near-contiguous run
            first = torch.full((distinct.shape[0],), self.n_svms, dtype=torch.long)
            first.scatter_reduce_(0, inverse, self.owner[keep], reduce="amin")
            order = torch.sort(first, stable=True).indices
            rank = torch.empty_like(order)
            rank[order] = torch.arange(order.numel())
            coef = torch.zeros(distinct.shape[0], self.n_svms, dtype=torch.float64)
            coef.index_put_((rank[inverse], self.owner[keep]), self.dual[keep].to(torch.float64), accumulate=True)
            groups.append((g, distinct[order], coef, _coefficient_blocks(coef)))
        return groups

    def probability(self, decision: torch.Tensor) -> torch.Tensor:
        """(Q, n) Platt probabilities of (Q, n) decision values (libsvm's sigmoid)."""
        if self.prob_a is None or self.prob_b is None:
            raise ValueError("this SVM array was trained without probability estimates (svm.score != probability)")
        a = self.prob_a.to(decision.device, torch.float64)[None]
        b = self.prob_b.to(decision.device, torch.float64)[None]
        return torch.sigmoid(-(a * decision + b))

    def state(self) -> dict[str, Any]:
        """Tensors and plain values only, for a ``weights_only`` checkpoint."""
        st: dict[str, Any] = {
            "format": STATE_FORMAT, "support": self.support.cpu(), "dual": self.dual.cpu(),
            "owner": self.owner.cpu(), "intercept": self.intercept.cpu(), "gamma": self.gamma.cpu(),
            "c": float(self.c), "gamma_multiple": float(self.gamma_multiple),
            "cv_accuracy": float(self.cv_accuracy),
        }
        if self.prob_a is not None:
            st["prob_a"], st["prob_b"] = self.prob_a.cpu(), self.prob_b.cpu()
        return st

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> SVMArray:
        """The array of :meth:`state`; ValueError on another layout."""
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            got = state.get("format") if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"SVM array state of format {got!r}, expected {STATE_FORMAT}")
        return cls(
            support=state["support"], dual=state["dual"], owner=state["owner"],
            intercept=state["intercept"], gamma=state["gamma"],
            prob_a=state.get("prob_a"), prob_b=state.get("prob_b"),
            c=float(state["c"]), gamma_multiple=float(state["gamma_multiple"]),
            cv_accuracy=float(state["cv_accuracy"]),
        )


#: SVMs per block of the decision function's product: with ``negatives: adjacent`` (about ten
#: segments' vectors per SVM) 16 did about four times fewer multiply-adds than the dense product
#: of 358 SVMs, at the best time of 8-64 (``docs/svm.md``).
COEFFICIENT_BLOCK = 16


def _coefficient_blocks(coef: torch.Tensor, width: int = COEFFICIENT_BLOCK) -> list[tuple[int, int, int, int]]:
    """Blocks (j0, j1, lo, hi) of ``width`` consecutive SVMs (columns j0..j1-1) with the
    smallest row range lo..hi-1 holding every nonzero coefficient of theirs.

    Args:
        coef: (U, n) dual coefficients.

    Returns:
        The blocks in column order; an SVM block without a nonzero coefficient is left out
        (its decision values are its intercepts).
    """
    blocks = []
    used = coef != 0
    for j0 in range(0, coef.shape[1], width):
        j1 = min(j0 + width, coef.shape[1])
        rows = used[:, j0:j1].any(1).nonzero().squeeze(1)
        if rows.numel():
            blocks.append((j0, j1, int(rows[0]), int(rows[-1]) + 1))
    return blocks
