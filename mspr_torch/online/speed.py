"""Speed search frame by frame: the batch stages of matching without distance, streamed.

Without distance, batch multi-scale matching (:mod:`mspr_torch.methods.speed_stages`)
verifies the query under every constant speed of the grid, holds the query's stops where
the grid's answers place them, and verifies it again along the speed profile the grid
traces (a causal running median) and around it; each frame keeps the most confident
answer. Every piece is causal: a frame's answer depends on the frames up to it only.
:class:`StreamingSpeedSearch` keeps, per hypothesis, the pseudo-distance of every frame
seen (the query resampled to one step per reference frame, as
:func:`~mspr_torch.matching.resample_by_distance` does with ``causal=True``), and for
each new frame verifies, under each hypothesis, only the window that ends at the last
step the frame has reached, with the batch verifier. Its answers are the batch answers
frame by frame (``tests/online/test_speed_stream.py``).

The one thing batch matching knows that a stream does not is the query's length: with
``speed_search.when=auto`` batch runs skip the search on routes too short for the slowest
hypothesis (``min_windows``); a stream searches from the first frame.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from mspr_torch.match import Match
from mspr_torch.matching import ScaleDistances, ScaleWindowSums, SpeedSearch, best_per_frame, interpolated_speed
from mspr_torch.matching.single_scale import diagonal_sums
from mspr_torch.matching.stationary import (
    HOLD_LOOKBACK,
    StillRule,
    holds_stop,
    near_reference_stops,
    stationary_frames,
)
from mspr_torch.verification import CoarseToFine
from mspr_torch.verification.coarse_to_fine import MultiScaleMatch

log = logging.getLogger(__name__)

#: A frame within this of a step has reached it (``resample_by_distance(causal=True)`` at a 1-frame step).
STEP_TOLERANCE = 1e-9


class PseudoDistance:
    """One hypothesis's pseudo-distance of each query frame, in reference frames, grown frame by frame."""

    def __init__(self) -> None:
        self._d = np.zeros(1024, dtype=np.float64)
        self.n = 0

    def append(self, value: float) -> None:
        if self.n == self._d.size:
            self._d = np.concatenate([self._d, np.zeros_like(self._d)])
        self._d[self.n] = value
        self.n += 1

    def last(self) -> float:
        return float(self._d[self.n - 1])

    def step_of(self, frame: int) -> int:
        """The last step frame ``frame`` has reached."""
        return int(math.floor(self._d[frame] + STEP_TOLERANCE))

    def shown(self, lo: int, hi: int) -> np.ndarray:
        """(hi - lo + 1,) the frame shown at each step lo..hi: the first that reaches it."""
        return np.searchsorted(self._d[: self.n], np.arange(lo, hi + 1, dtype=np.float64) - STEP_TOLERANCE, "left")


@dataclass
class StreamAnswer:
    """One frame's answer: reference frame (-1: none), cost (+inf: none), speed (NaN: none)
    and the verification that gave it (None: none)."""

    index: int
    cost: float
    speed: float
    verified: MultiScaleMatch | None


@dataclass
class _Hypothesis:
    """A speed hypothesis of one stage: its pseudo-distances and the last window it verified."""

    distance: PseudoDistance
    speed_at: Callable[[int], float]  # frame -> reported speed (reference frames per query frame)
    cached: dict[int, tuple[int, StreamAnswer]] = field(default_factory=dict)  # scale limit -> (step, answer)
    # window length -> (step, (M, P) float64 sums of the window ending there), kept up to date
    sums: dict[int, tuple[int, torch.Tensor]] = field(default_factory=dict)


NO_ANSWER = StreamAnswer(-1, math.inf, math.nan, None)


class StreamingSpeedSearch:
    """The grid, held stops and the speed profile of batch multi-scale matching, one frame at a time.

    Args:
        search: the run's speed search (``profile="grid"``; the alignment is not streamed).
        verifier: the run's CoarseToFine (end-anchored windows, stride 1).
        sizes: the window lengths of the hierarchy, smallest first.
        reference: (R, P) the reference's PCA features as extracted (for its stops).
        history: frames of distance rows the caller keeps (a window older than that is
            verified with the steps still held, and a warning is logged once).
    """

    def __init__(
        self, search: SpeedSearch, verifier: CoarseToFine, sizes: Sequence[int], reference: torch.Tensor,
        history: int,
    ) -> None:
        if search.profile != "grid":
            raise ValueError(f"streaming speed search follows the grid's profile; speed_search.profile="
                             f"{search.profile!r} (the monotone alignment) is not streamed")
        if search.smoothing_frames != 1:
            raise ValueError(f"streaming speed search picks each frame's most confident hypothesis; "
                             f"speed_search.smoothing_frames={search.smoothing_frames} is not streamed")
        self.search = search
        self.verifier = verifier
        self.sizes = sorted(int(s) for s in sizes)
        self.history = int(history)
        self.speeds = search.speeds
        self.factors = search.refine_factors
        self.profile_frames = search.profile_frames
        # where the profile changes, the profile's and the grid's answers use only this many
        # smallest windows, as batch (speed_stages.changing_scale_cap); None: every scale everywhere
        self._short = search.short_scales(self.sizes)
        self._ref_near_stop = None
        if search.profile_frames and search.stationary_ratio > 0:
            ref_still = stationary_frames(reference, search.stationary_ratio, search.stationary_window)
            self._ref_near_stop = near_reference_stops(ref_still)
        self.reset()

    @staticmethod
    def history_needed(search: SpeedSearch, sizes: Sequence[int], stop_frames: int) -> int:
        """Frames of rows a window may reach back: the longest window at the slowest speed tried,
        plus ``stop_frames`` held inside it."""
        slowest = min(search.speeds) * min(search.refine_factors)
        return int(math.ceil(max(sizes) / slowest)) + 2 + int(stop_frames)

    def reset(self) -> None:
        """Forget the query seen so far."""
        self.frame = 0
        self._prev_raw: torch.Tensor | None = None
        self._still_rule = StillRule(self.search.stationary_ratio, self.search.stationary_window)
        self._still_prev = False
        self._stop_start = -1
        self._stop_held = False
        self.held: list[bool] = []
        self.any_held = False
        self.grid_answers: list[int] = []
        self._grid = [_Hypothesis(PseudoDistance(), lambda f, v=v: v) for v in self.speeds]
        self._held_grid = [_Hypothesis(PseudoDistance(), self._held_speed(v)) for v in self.speeds]
        self._kept_log: list[float] = []  # log speed estimate of every frame not held
        self.profile: list[float] = []  # the speed profile, per frame (empty until the first estimate)
        self.recent: list[float] = []  # the recent speed (changing_lag_frames), per frame; NaN unknown
        self._pending = 0  # frames before the first estimate (their profile is the first one)
        self._candidates = [_Hypothesis(PseudoDistance(), self._candidate_speed(f)) for f in self.factors]
        self._warned = False
        # per scale (M, H, R) float64 copies of the distance rows, frame g at row g % H: the
        # running window sums read each row under every hypothesis, converted once here
        self._rows64: list[torch.Tensor] | None = None

    def _held_speed(self, v: float):
        return lambda f: 0.0 if self.held[f] else v

    def _candidate_speed(self, factor: float):
        return lambda f: 0.0 if self.held[f] else self.profile[f] * factor

    # ------------------------------------------------------------------ one frame
    def step(self, raw: torch.Tensor, rows: Sequence[torch.Tensor]) -> StreamAnswer:
        """The answer for the next query frame.

        Args:
            raw: (P,) the frame's PCA features as extracted (for its stops).
            rows: per scale (M, >= H, R) distance rows, frame g at row g % H (H: ``history``),
                this frame's included.
        """
        f = self.frame
        self.frame += 1
        self._mirror_rows(f, rows)
        held = self._held_now(f, raw)
        self.held.append(held)
        self.any_held = self.any_held or held
        for hyp, v in zip(self._grid, self.speeds):
            hyp.distance.append(f * v)  # query_steps: arange(Q) * v
        for hyp, v in zip(self._held_grid, self.speeds):
            hyp.distance.append(0.0 if f == 0 else hyp.distance.last() + (0.0 if held else v))
        grid, grid_matches = self._stage(self._grid, f, rows)
        self.grid_answers.append(grid.index)
        if not self.profile_frames:
            return grid
        stage, matches = (self._stage(self._held_grid, f, rows) if self.any_held else (grid, grid_matches))
        self._update_profile(f, matches, held)
        if self._pending:  # no estimate yet: nothing to resample along
            return NO_ANSWER if not self.search.keep_grid else stage
        for hyp, factor in zip(self._candidates, self.factors):
            while hyp.distance.n <= f:
                g = hyp.distance.n
                move = 0.0 if (g == 0 or self.held[g]) else self.profile[g - 1] * factor
                hyp.distance.append(0.0 if g == 0 else hyp.distance.last() + move)
        answer, _ = self._stage(self._candidates, f, rows, limited=True)
        if self.search.keep_grid or self._changing(f):
            if self._short is not None:  # the grid again, on the short windows where the speed changes
                stage, _ = self._stage(self._held_grid if self.any_held else self._grid, f, rows, limited=True)
            answer = _best([answer, stage])
        return answer

    def _mirror_rows(self, f: int, rows: Sequence[torch.Tensor]) -> None:
        """Copy frame f's distance row of every scale into the float64 rows."""
        hist, slot = self.history, f % self.history
        if self._rows64 is None:
            self._rows64 = [torch.zeros(r.shape[0], hist, r.shape[2], dtype=torch.float64, device=r.device)
                            for r in rows]
        for m, r in zip(self._rows64, rows):
            m[:, slot] = r[:, slot]

    def _changing(self, f: int) -> bool:
        """speed_changing at frame f: the profile's range over the last frames exceeds the ratio."""
        ratio, settle = self.search.changing_ratio, self.profile_frames - 1
        if ratio is None or f < settle:
            return False
        window = self.profile[max(settle, f - self.search.changing_frames + 1) : f + 1]
        if max(window) > ratio * min(window):
            return True
        recent = self.recent[f] if self.search.changing_lag_frames else math.nan
        return recent > ratio * self.profile[f] or self.profile[f] > ratio * recent  # False on NaN

    def _held_now(self, f: int, raw: torch.Tensor) -> bool:
        """Whether frame f is held still (stationary_frames, then stops_to_hold, causally)."""
        x = raw.detach().double().cpu()
        still = False
        if self._prev_raw is not None:
            still = self._still_rule.still(float((x - self._prev_raw).pow(2).sum()))
        self._prev_raw = x
        if self._ref_near_stop is None:
            return False
        if not still:
            self._still_prev = False
            return False
        if not self._still_prev:  # a stop starts: its first frame moves on
            self._still_prev, self._stop_start, self._stop_held = True, f, False
            return False
        if f == self._stop_start + 1:  # two in a row: placed by the grid's answers before it
            before = self.grid_answers[max(0, self._stop_start - HOLD_LOOKBACK) : self._stop_start]
            self._stop_held = holds_stop(torch.tensor(before, dtype=torch.long), self._ref_near_stop)
        return self._stop_held

    def _update_profile(self, f: int, matches: list[Match], held: bool) -> None:
        """Append frame f's value of the speed profile (speed_profile(est, W, skip=held))."""
        estimate = interpolated_speed(matches, list(self.speeds))  # (1,)
        if held:
            self.recent.append(self.recent[-1] if self.recent else math.nan)
            if self.profile:
                self.profile.append(self.profile[-1])
            else:
                self._pending += 1
            return
        self._kept_log.append(float(torch.log(estimate.double())[0]))
        lag = self.search.changing_lag_frames
        self.recent.append(self._median_speed(lag) if lag else math.nan)
        value = self._median_speed(self.profile_frames)
        if math.isnan(value):
            if self.profile:
                raise RuntimeError("speed profile lost its estimate")  # batch would resample along NaN
            self._pending += 1
            return
        if not self.profile:  # frames before the first estimate take it
            self.profile.extend([value] * self._pending)
            self._pending = 0
        self.profile.append(value)

    def _median_speed(self, window: int) -> float:
        """exp of the median of the last ``window`` finite log estimates kept (NaN: none)."""
        vals = torch.tensor(self._kept_log[-window:], dtype=torch.float64)
        vals = vals[torch.isfinite(vals)]
        return float(torch.exp(vals.median())) if vals.numel() else math.nan

    def _stage(
        self, hyps: list[_Hypothesis], f: int, rows: Sequence[torch.Tensor], limited: bool = False
    ) -> tuple[StreamAnswer, list[Match]]:
        """Every hypothesis's answer at frame f, and the most confident (``limited``: with the
        short windows only where the speed changes)."""
        caps: dict[int, int] = {}  # the stage's common scales at each last frame shown
        answers = [self._verify(h, f, hyps, rows, limited, caps) for h in hyps]
        matches = [_as_match(a) for a in answers]
        return answers[int(best_per_frame(matches)[1][0])], matches

    def _common_scales(self, hyps: list[_Hypothesis], frame: int) -> int:
        """common_scale_counts at one frame: the scales that fit under every hypothesis of the stage."""
        return min(sum(1 for s in self.sizes if h.distance.step_of(frame) - (s - 1) >= 0) for h in hyps)

    def _verify(
        self, hyp: _Hypothesis, f: int, stage: list[_Hypothesis], rows: Sequence[torch.Tensor], limited: bool,
        caps: dict[int, int],
    ) -> StreamAnswer:
        """Verify the window of ``hyp`` ending at frame f's last step (``caps``: the stage's common
        scales per last frame shown, filled as they are needed)."""
        k = hyp.distance.step_of(f)
        # the window's hierarchy: the short windows where the speed changes at the frame its last step shows
        limit = len(self.sizes)
        if limited and self._short is not None and self._changing(int(hyp.distance.shown(k, k)[0])):
            limit = self._short
        cached = hyp.cached.get(limit)
        if cached is not None and cached[0] == k:  # no new step: the same window
            a = cached[1]
            return StreamAnswer(a.index, a.cost, hyp.speed_at(f) if a.index >= 0 else math.nan, a.verified)
        n = min(k + 1, self.sizes[-1])
        if n < self.sizes[0]:
            return NO_ANSWER
        frames = hyp.distance.shown(k - n + 1, k)
        trimmed = f - int(frames[0]) >= self.history
        if trimmed:
            keep = f - frames < self.history
            if not self._warned:
                log.warning("a window reaches back %d frames, beyond the %d kept; it is verified with the "
                            "steps still held", f - int(frames[0]), self.history)
                self._warned = True
            frames = frames[keep]
            n = frames.size
            if n < self.sizes[0]:
                return NO_ANSWER
        last = int(frames[-1])
        if last not in caps:
            caps[last] = self._common_scales(stage, last)
        cap = caps[last]
        dev = rows[0].device
        slots = torch.as_tensor(frames % self.history, dtype=torch.long, device=dev)
        scales = []
        for s, r, r64 in zip(self.sizes, rows, self._rows64):
            if s > n:
                continue
            sums = None if trimmed else self._window_sums(hyp, s, k, r64, f)
            scales.append(ScaleDistances(s, r, slots) if sums is None else ScaleWindowSums(s, sums, n, r.dtype))
        result = self.verifier(scales, hierarchy_sizes=self.sizes, last_window_only=True, scale_frames=False,
                               max_scales=torch.full((n,), cap, dtype=torch.long, device=dev),
                               scale_limit=torch.full((n,), limit, dtype=torch.long, device=dev))
        index, cost = int(result.match.index[-1]), float(result.match.cost[-1])
        answer = (StreamAnswer(index, cost, math.nan, result) if index >= 0
                  else StreamAnswer(-1, cost, math.nan, None))
        hyp.cached[limit] = (k, answer)
        return StreamAnswer(index, cost, hyp.speed_at(f) if index >= 0 else math.nan, answer.verified)

    def _window_sums(self, hyp: _Hypothesis, size: int, k: int, rows: torch.Tensor, f: int) -> torch.Tensor | None:
        """(M, P) float64 sums of the window of ``size`` steps ending at step k of ``hyp``.

        From the hypothesis's sums at an earlier step, step by step: the window moves one
        step along the diagonal, so ``W_j[p] = W_{j-1}[p - 1] + d_j[p + S - 1] - d_{j-S}[p - 1]``
        (and ``W_j[0]`` summed anew): two rows per step instead of S. In float64, so that
        the running additions and subtractions stay exact to far below float32's rounding.
        None where the rows needed are no longer held (the caller sums the window's rows).

        Args:
            rows: (M, H, R) float64 the scale's distance rows, frame g at row g % H. f: this frame.
        """
        hist = self.history
        state = hyp.sums.get(size)
        if state is not None and state[0] == k:
            return state[1]
        if state is not None and size - 1 <= state[0] < k <= state[0] + size:
            lo = state[0] + 1 - size  # the step that leaves the first window moved
            shown = hyp.distance.shown(lo, k)  # frames at steps lo .. k
            if f - int(shown[0]) < hist:
                slot = torch.as_tensor(shown % hist, dtype=torch.long, device=rows.device)
                cols = torch.arange(size, device=rows.device)
                total = state[1]
                for j in range(state[0] + 1, k + 1):
                    i = j - lo  # position of step j in shown
                    new, old = rows[:, slot[i]], rows[:, slot[i - size]]  # [M, R]
                    nxt = torch.empty_like(total)
                    torch.add(total[:, :-1], new[:, size:], out=nxt[:, 1:])
                    nxt[:, 1:] -= old[:, : total.shape[1] - 1]
                    nxt[:, 0] = rows[:, slot[i - size + 1 : i + 1], cols].sum(1)  # [M, S] -> [M]
                    total = nxt
                hyp.sums[size] = (k, total)
                return total
        shown = hyp.distance.shown(k - size + 1, k)
        if f - int(shown[0]) >= hist:
            return None
        slot = torch.as_tensor(shown % hist, dtype=torch.long, device=rows.device)
        total = diagonal_sums(rows[:, slot])
        hyp.sums[size] = (k, total)
        return total


def _as_match(a: StreamAnswer) -> Match:
    """A one-frame Match of an answer (for the batch's per-frame functions)."""
    speed = torch.tensor([a.speed], dtype=torch.float64)
    return Match(torch.tensor([a.index]), torch.tensor([a.cost]), None, speed)


def _best(answers: list[StreamAnswer]) -> StreamAnswer:
    """best_per_frame of one frame: the lowest cost, the first on ties."""
    _, winner = best_per_frame([_as_match(a) for a in answers])
    return answers[int(winner[0])]
