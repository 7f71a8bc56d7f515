"""Centring the query traverse on its mean feature: causally (online) or offline.

Subtracting a traverse's mean feature removes the global appearance shift between
traverses (day and night, summer and winter). A robot driving the query only knows
the frames seen so far, so the default is **causal**: frame t is centred on the
running mean of frames 0..t. The first frames' mean is noisy (frame 0 minus itself
is the zero vector), so the running mean starts from the reference's mean, weighted
as ``warmup_frames`` frames, and moves to the query's own mean as frames arrive:

    m_t = (sum_{i<=t} q_i + w * mean_ref) / (t + 1 + w),    q'_t = q_t - m_t

After w frames the query's own frames carry half the weight, and the prior fades as
1 / t. **Offline** centring subtracts the mean of the whole query traverse, future
frames included: a figure a robot cannot reach, kept as an explicit option.

:class:`RunningCentring` is the same formula one frame at a time (the streaming
localiser's state); both accumulate in float64 in frame order, so they agree.
"""

from __future__ import annotations

import logging

import torch

log = logging.getLogger(__name__)

#: ``pipeline.center_per_traverse`` values.
CENTRING_MODES = ("causal", "offline", "none")


def centring_mode(value: object) -> str:
    """The centring mode of a ``pipeline.center_per_traverse`` value.

    ``causal`` | ``offline`` | ``none``; booleans keep their former meaning (true: the
    whole-traverse mean, i.e. ``offline``; false: ``none``).
    """
    if value is True:
        log.warning("pipeline.center_per_traverse=true is the offline whole-traverse mean (future query "
                    "frames included); say 'offline' to keep it, or 'causal' for what a robot gets")
        return "offline"
    if value in (False, None):
        return "none"
    if isinstance(value, str) and value.lower() in CENTRING_MODES:
        return value.lower()
    raise ValueError(f"pipeline.center_per_traverse must be one of {list(CENTRING_MODES)}, got {value!r}")


def causal_centre(query: torch.Tensor, prior: torch.Tensor, warmup_frames: float) -> torch.Tensor:
    """Centre every query frame on the running mean of the frames up to it.

    Args:
        query: (Q, D) query features in frame order.
        prior: (D,) mean the running mean starts from (the reference's mean).
        warmup_frames: w >= 0, the prior's weight in frames.

    Returns:
        (Q, D) ``q_t - m_t`` with m_t as in the module docstring, dtype of ``query``.
    """
    _check_warmup(warmup_frames)
    if query.ndim != 2 or prior.shape != query.shape[1:]:
        raise ValueError(f"query must be (Q, D) and prior (D,), got {tuple(query.shape)} and {tuple(prior.shape)}")
    q64 = query.double()
    sums = torch.cumsum(q64, dim=0) + float(warmup_frames) * prior.double()
    counts = torch.arange(1, query.shape[0] + 1, dtype=torch.float64, device=query.device) + float(warmup_frames)
    return (q64 - sums / counts[:, None]).to(query.dtype)


def centre_pair(
    query: torch.Tensor, reference: torch.Tensor, mode: str, warmup_frames: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre both traverses: the reference on its own mean, the query per ``mode``.

    Args:
        query: (Q, D). reference: (R, D).
        mode: "causal", "offline" or "none".
        warmup_frames: the causal prior's weight in frames.

    Returns:
        (query (Q, D), reference (R, D)), centred.
    """
    if mode == "none":
        return query, reference
    ref_mean = reference.mean(0)
    reference = reference - ref_mean
    if mode == "offline":
        return query - query.mean(0, keepdim=True), reference
    if mode == "causal":
        # the reference is now centred: its mean, the prior, is the origin of this space
        return causal_centre(query - ref_mean, torch.zeros_like(ref_mean), warmup_frames), reference
    raise ValueError(f"centring mode must be one of {list(CENTRING_MODES)}, got {mode!r}")


class RunningCentring:
    """:func:`causal_centre` one frame at a time.

    Args:
        prior: (D,) the reference's mean. warmup_frames: the prior's weight in frames.
    """

    def __init__(self, prior: torch.Tensor, warmup_frames: float) -> None:
        _check_warmup(warmup_frames)
        self.prior = prior.double()
        self.warmup_frames = float(warmup_frames)
        self.reset()

    def reset(self) -> None:
        """Forget every frame seen."""
        self.sum = self.warmup_frames * self.prior.clone()
        self.count = self.warmup_frames

    def step(self, x: torch.Tensor) -> torch.Tensor:
        """(D,) the next query frame -> (D,) centred on the running mean, dtype of ``x``."""
        self.sum = self.sum + x.double()
        self.count += 1.0
        return (x.double() - self.sum / self.count).to(x.dtype)


def _check_warmup(warmup_frames: float) -> None:
    if not (isinstance(warmup_frames, (int, float)) and warmup_frames >= 0):
        raise ValueError(f"pipeline.centring_warmup_frames must be a number >= 0 (frames), got {warmup_frames!r}")
