"""The LMNN loss as an autograd function whose backward is the precomputed exact gradient.

The forward pass evaluates the per-head losses and, when ``emb`` needs a gradient,
their gradient w.r.t. ``emb`` in the same pass (:mod:`.lmnn_gradients`); the backward
pass only scales it by the incoming gradient. No graph over the pairs is kept.
"""

from __future__ import annotations

from typing import Any

import torch

from mspr_torch.heads.lmnn_gradients import (
    LMNNObjective,
    candidate_value_and_grad,
    dense_value_and_grad,
)


class LMNNFunction(torch.autograd.Function):
    """Per-head LMNN losses (H,) of (H, N, E) embeddings, differentiable w.r.t. the embeddings.

    ``LMNNFunction.apply(emb, labels, targets, candidates, anchors, objective, max_chunk_elements)``
    with emb (H, N, E) float32 or float64, labels (H, N) long, targets (H, N, k) long,
    candidates (H, N, K) long or None (dense), anchors (A,) long, all on one device.
    """

    @staticmethod
    def forward(
        ctx: Any,
        emb: torch.Tensor,
        labels: torch.Tensor,
        targets: torch.Tensor,
        candidates: torch.Tensor | None,
        anchors: torch.Tensor,
        objective: LMNNObjective,
        max_chunk_elements: int,
    ) -> torch.Tensor:
        args = (objective, max_chunk_elements, ctx.needs_input_grad[0])
        if candidates is None:
            loss, grad = dense_value_and_grad(emb, labels, targets, anchors, *args)
        else:
            loss, grad = candidate_value_and_grad(emb, labels, targets, candidates, anchors, *args)
        ctx.save_for_backward(grad if grad is not None else emb.new_zeros(()))
        return loss

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor):  # grad_out: (H,)
        (grad,) = ctx.saved_tensors
        g = grad_out.view(-1, 1, 1) * grad if ctx.needs_input_grad[0] else None
        return g, None, None, None, None, None, None
