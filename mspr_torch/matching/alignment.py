"""A causal speed profile from a monotone alignment of the query to the reference.

A query driven at a speed that keeps changing (accelerating, braking, stopping) fits
no straight line over a long window, and a grid of constant speeds picks each
frame's speed with a bias there. Here the query is aligned to the reference by
dynamic programming instead, in the spirit of flexible sequence matching (Vysotska &
Stachniss) and HMM sequence matching (Hansen & Browning): at query frame t every
reference frame p holds the cost of the best monotone path ending at (t, p), each
query frame advancing 0 .. ``max_step`` reference frames,

    C_t(p) = z_t(p) + min( min_k C_{t-1}(p - k) + lambda |k - 1|,  min_p' C_{t-1}(p') + rho ),

with z_t the query frame's z-scored distance row, lambda the price of not advancing
one frame per frame (a stop, or a faster step) and rho the price of a restart (the
path lost, or the query entering the route elsewhere).

At every frame t the best path ending at t is traced back over the last W frames
(hindsight on the past only) and a low-order polynomial fitted to its reference
positions gives the speed at t: its slope at the newest frame. Each frame's speed
therefore depends only on frames up to it, and the slope at the end of a quadratic
does not lag behind a speed that changes smoothly, as a running mean or median of
past estimates would. Integrated, the profile is a visual odometer of the query in
reference frames, along which the query is resampled once and matched with the fast
equal-speed sums (:func:`~mspr_torch.matching.speeds.query_steps_along`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch

from mspr_torch.matching.distances import pairwise_sq_dist

#: Query rows of distances computed at a time (their (rows, R) block is all that is held).
ROWS_PER_BLOCK = 256


def relative_speeds(factors: Sequence[float], name: str) -> tuple[float, ...]:
    """``(1.0, *the other factors ascending)``; ValueError naming ``name`` unless all are positive."""
    try:
        values = [float(f) for f in factors]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a list of positive numbers, got {factors!r}") from None
    if any(not (f > 0 and math.isfinite(f)) for f in values):
        raise ValueError(f"{name} must be positive, got {list(factors)}")
    return (1.0, *sorted(f for f in values if f != 1.0))


class AlignmentProfile:
    """Settings of the alignment speed profile (``speed_search.alignment``).

    Args:
        step_penalty: lambda, the cost (in z-scored distance units) per reference frame
            a step differs from one (0 = a stop, 2, 3 = faster).
        restart_penalty: rho, the cost of starting a new path anywhere.
        max_step: the most reference frames one query frame may advance (the fastest
            speed the alignment can follow).
        fit_frames: W, query frames of the traced-back path the speed is fitted on.
        fit_degree: 1 (a line: the mean slope over W frames, which lags a changing
            speed by about W / 2) or 2 (a quadratic: its slope at the newest frame).
        min_speed: floor of the profile (it must stay positive; a stop is then
            about ``min_speed`` reference frames per frame).
        refine_factors: relative speeds around this profile the query is also matched
            at (and 1). Wider than the grid profile's (``speed_search.refine_factors``):
            the quadratic's end slope errs by more than the grid's few per cent.
    """

    def __init__(
        self,
        *,
        step_penalty: float = 0.3,
        restart_penalty: float = 10.0,
        max_step: int = 3,
        fit_frames: int = 48,
        fit_degree: int = 2,
        min_speed: float = 0.02,
        refine_factors: Sequence[float] = (0.92, 0.96, 1.04, 1.08),
    ) -> None:
        checks = {
            "step_penalty": (step_penalty, step_penalty >= 0 and math.isfinite(step_penalty), ">= 0"),
            "restart_penalty": (restart_penalty, restart_penalty > 0 and math.isfinite(restart_penalty), "> 0"),
            "min_speed": (min_speed, min_speed > 0 and math.isfinite(min_speed), "> 0"),
        }
        for name, (value, ok, want) in checks.items():
            if not ok:
                raise ValueError(f"speed_search.alignment.{name} must be {want}, got {value!r}")
        if not (isinstance(max_step, int) and max_step >= 2):
            raise ValueError(f"speed_search.alignment.max_step must be an int >= 2, got {max_step!r}")
        if not (isinstance(fit_frames, int) and fit_frames >= 8):
            raise ValueError(f"speed_search.alignment.fit_frames must be an int >= 8, got {fit_frames!r}")
        if fit_degree not in (1, 2):
            raise ValueError(f"speed_search.alignment.fit_degree must be 1 or 2, got {fit_degree!r}")
        self.step_penalty = float(step_penalty)
        self.restart_penalty = float(restart_penalty)
        self.max_step = max_step
        self.fit_frames = fit_frames
        self.fit_degree = fit_degree
        self.min_speed = float(min_speed)
        self.refine_factors = relative_speeds(refine_factors, "speed_search.alignment.refine_factors")

    def __repr__(self) -> str:
        return (f"AlignmentProfile(step_penalty={self.step_penalty}, restart_penalty={self.restart_penalty}, "
                f"max_step={self.max_step}, fit_frames={self.fit_frames}, fit_degree={self.fit_degree}, "
                f"refine_factors={list(self.refine_factors)})")

    def profile(self, query: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        """The causal speed profile of a query against a reference.

        Args:
            query: (Q, E) query embeddings. ref: (R, E) reference embeddings (same space).

        Returns:
            (Q,) float64 positive speeds, reference frames per query frame, on the CPU.
        """
        if query.ndim != 2 or ref.ndim != 2 or query.shape[1] != ref.shape[1]:
            raise ValueError(f"query (Q, E) and ref (R, E) must share E, got {tuple(query.shape)} and "
                             f"{tuple(ref.shape)}")

        def rows(lo: int, hi: int) -> torch.Tensor:
            return pairwise_sq_dist(query[lo:hi], ref)

        return self.profile_from_rows(rows, query.shape[0], ref.shape[0])

    def profile_from_rows(self, rows: Callable[[int, int], torch.Tensor], n_query: int, n_ref: int) -> torch.Tensor:
        """As :meth:`profile`, from a function giving distance rows ``lo:hi`` as (hi - lo, R)."""
        back, ends = align(rows, n_query, n_ref, step_penalty=self.step_penalty,
                           restart_penalty=self.restart_penalty, max_step=self.max_step)
        speed = path_slopes(back, ends, self.fit_frames, self.fit_degree)
        return torch.from_numpy(np.clip(speed, self.min_speed, float(self.max_step)))


def align(
    rows: Callable[[int, int], torch.Tensor],
    n_query: int,
    n_ref: int,
    *,
    step_penalty: float,
    restart_penalty: float,
    max_step: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Causal monotone alignment by dynamic programming (see the module docstring).

    Args:
        rows: ``rows(lo, hi)`` -> (hi - lo, R) distances of query frames lo..hi-1 to
            every reference frame (any device; z-scored here, row by row).
        n_query: Q. n_ref: R.
        step_penalty, restart_penalty, max_step: lambda, rho and the largest step.

    Returns:
        back: (Q, R) int8, the step k into (t, p) of the best path ending there
            (-1: the path restarts at t; row 0 is all -1).
        ends: (Q,) int64, the reference frame where the best path ending at t ends.
    """
    if n_query < 1 or n_ref < 1:
        raise ValueError(f"need at least one query and one reference frame, got {n_query} and {n_ref}")
    back = np.full((n_query, n_ref), -1, dtype=np.int8)
    ends = np.zeros(n_query, dtype=np.int64)
    pen = [step_penalty * abs(k - 1) for k in range(max_step + 1)]
    cost = None
    cand = None
    for lo in range(0, n_query, ROWS_PER_BLOCK):
        hi = min(n_query, lo + ROWS_PER_BLOCK)
        z = _zscore(rows(lo, hi).double())
        if z.shape != (hi - lo, n_ref):
            raise ValueError(f"rows({lo}, {hi}) must be ({hi - lo}, {n_ref}), got {tuple(z.shape)}")
        if cand is None:
            cand = torch.empty(max_step + 1, n_ref, dtype=z.dtype, device=z.device)
        for i in range(hi - lo):
            t = lo + i
            if cost is None:
                cost = z[i].clone()
            else:
                cand.fill_(float("inf"))
                for k in range(max_step + 1):
                    cand[k, k:] = cost[: n_ref - k] + pen[k]
                best, step = cand.min(0)
                restart = cost.min() + restart_penalty
                fresh = restart < best
                cost = z[i] + torch.where(fresh, restart, best)
                cost -= cost.min()  # only differences matter; keeps the sums bounded
                back[t] = torch.where(fresh, -1, step).to(torch.int8).cpu().numpy()
            ends[t] = int(cost.argmin())
    return back, ends


def path_slopes(back: np.ndarray, ends: np.ndarray, fit_frames: int, fit_degree: int) -> np.ndarray:
    """Per query frame, the slope at its newest frame of the best path traced back W frames.

    Args:
        back: (Q, R) int8 steps of :func:`align`. ends: (Q,) the best path's end per frame.
        fit_frames: W. fit_degree: 1 or 2.

    Returns:
        (Q,) float64 speeds; a frame whose path is shorter than 8 frames keeps the
        previous frame's speed (1.0 at the start).
    """
    n_query = back.shape[0]
    weights = _end_slope_weights(fit_frames, fit_degree)
    speed = np.ones(n_query, dtype=np.float64)
    path = np.empty(fit_frames, dtype=np.float64)  # reused: the first n entries are this frame's
    for t in range(n_query):
        p, f, n = int(ends[t]), t, 1
        path[0] = p
        while f > 0 and n < fit_frames:
            k = int(back[f, p])
            if k < 0:
                break
            p -= k
            f -= 1
            path[n] = p
            n += 1
        if n < 8:
            speed[t] = speed[t - 1] if t else 1.0
            continue
        # path[0] is the newest frame; weights[n] give the slope at it from n points
        speed[t] = -float(weights[n] @ path[:n])
    return speed


def _end_slope_weights(max_points: int, degree: int) -> list[np.ndarray | None]:
    """Per point count n, w (n,) with w @ y = d/dx of the least-squares fit at x = 0.

    y[j] is the value at x = j (j = 0 the newest, growing into the past), so the
    returned weights give the slope with respect to going back in time; callers negate.
    Fits of fewer than 16 points use a line (a quadratic is too noisy on so few).
    """
    out: list[np.ndarray | None] = [None] * (max_points + 1)
    for n in range(2, max_points + 1):
        x = np.arange(n, dtype=np.float64)
        deg = degree if n >= 16 else 1
        vander = np.vander(x, deg + 1, increasing=True)  # columns 1, x, x^2
        out[n] = np.linalg.pinv(vander)[1]  # the coefficient of x: the slope at 0
    return out


def _zscore(d: torch.Tensor) -> torch.Tensor:
    """(k, R) -> each row minus its mean over its std (constant rows stay zero)."""
    mean = d.mean(1, keepdim=True)
    std = d.std(1, keepdim=True) if d.shape[1] > 1 else torch.ones_like(mean)
    return (d - mean) / std.clamp_min(1e-12)
