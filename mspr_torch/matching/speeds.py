"""Speed hypotheses: matching a query driven at an unknown speed, with no odometry.

Speed belongs to the vehicle, not to a scale. Under the hypothesis that the query
advances ``v`` reference frames per query frame, the query is resampled to one step
per reference frame (step k shows the first query frame that reaches it, ``ceil(k / v)``,
and each frame is answered at the last step it has reached, so no answer waits for a
later frame; 0.75x repeats every third frame and 1.33x drops every fourth), and the
fast equal-speed sums then apply
unchanged at every scale. Every scale's windows that share an anchor are matched
under the same hypothesis. Each query frame then keeps the hypothesis whose answer is
the most confident, which also tracks a speed that changes along the route: a
hypothesis is a local straight line through the windows ending at that frame.

Sequence costs of one window length are comparable across hypotheses (every window
has the same number of steps), so picking the lowest cost is the usual sequence
decision taken over one more dimension; the price at equal speed is more chances
of a confident false match (measured in ``docs/design.md``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from mspr_torch.match import Match
from mspr_torch.matching.alignment import AlignmentProfile, relative_speeds
from mspr_torch.matching.resample import ResampledTraverse, match_to_frames, resample_by_distance

WHEN = ("auto", "always", "never")
PROFILES = ("grid", "alignment", "both")


class SpeedSearch:
    """Which speed hypotheses sequence matching tries.

    Args:
        min_speed, max_speed: range of the query's speed relative to the reference
            (reference frames per query frame, or distance steps per step).
        count: hypotheses, spaced geometrically (equal ratios) over the range; 1.0 is
            always among them (added when the grid misses it), and is tried first, so
            it wins ties.
        when: "auto" (on when the traverses are matched frame by frame, i.e. have no
            distance to resample by, and the query is long enough, see
            ``min_windows``), "always" (also on distance steps: absorbs odometry scale
            error; and on short routes) or "never".
        min_windows: with "auto", speed search needs the slowest hypothesis to hold the
            longest window this many times (``min_speed * Q >= min_windows * S_max``).
            On shorter routes, few frames are verified by the long windows under every
            hypothesis, and the extra hypotheses mostly add confident false matches.
        smoothing_frames: query frames of the causal moving mean of each hypothesis's
            costs that picks the speed at each frame (1: the frame's own cost).
        profile_frames: 0 keeps each frame's best grid hypothesis. W > 0 refines: the
            speed between grid points with the lowest cost (:func:`interpolated_speed`)
            becomes a profile (causal running median over W frames,
            :func:`speed_profile`), and the query is matched again along the profile
            times each of ``refine_factors`` (and 1); each frame keeps the most
            confident of those. A grid can only come near a speed between its points,
            and long windows drift off a slightly wrong speed; the profile follows the
            actual one.
        refine_factors: relative speeds around the grid's profile tried when refining
            (2 % steps: at constant speeds the profile is 1.5-2 % off, more than 1 % of a
            96-frame window; the alignment's profile has its own, ``alignment.refine_factors``).
        profile: where multi-scale methods take the speed profile from: "alignment"
            (a causal monotone alignment of the finest scale's frames,
            :mod:`mspr_torch.matching.alignment`; the grid is then not verified) or
            "grid" (each frame's best constant hypothesis, as above) or "both" (the
            answers along either profile compete frame by frame). Single-scale
            methods always take each frame's best grid hypothesis.
        alignment: the alignment's settings (an :class:`AlignmentProfile` or its
            keyword arguments).
        shared_distances_gb: hypotheses share one distance matrix per head (computed
            once) when all scales' matrices fit in this many GiB; above it (or at 0) each
            hypothesis computes its own rows, in chunks.
        stationary_ratio: with a profile, multi-scale methods hold the query still on
            frames that repeat the previous one (squared feature distance at most this
            times the running median of the moving frames',
            :func:`~mspr_torch.matching.stationary.stationary_frames`) where the reference
            keeps moving (:func:`~mspr_torch.matching.stationary.stops_to_hold`); 0: off.
        stationary_window: moving frames of that running median.
        keep_grid: with a profile, multi-scale methods let each frame's best grid answer
            compete with the answers along the profile, frame by frame (the most confident
            stays): where the profile has wandered off (a look-alike stretch), the grid
            still holds the constant speed that fits. Off by default: it pays on
            nordland_dev but lets in the grid's confident near misses where windows under
            a wrong speed still fit (the synthetic walk of the tests; ``docs/design.md``).
        changing_ratio: with a profile, where the profile's largest and smallest speeds
            over the last ``changing_frames`` frames differ by more than this ratio, the
            speed is changing: there each frame's best grid answer competes with the
            profile's (as ``keep_grid`` everywhere). A running median lags a changing
            speed, and windows resampled along it are bent; the grid's constant
            hypotheses fit the windows' own mean speed. Not before the profile's median
            has filled its window (``profile_frames``). None: off.
        changing_frames: frames of that range (causal).
        changing_max_frames: where the speed is changing, multi-scale sequence
            verification uses only the windows of at most this many frames (the finest
            always), for the profile's answers and the grid's that compete with them:
            a window is matched along a straight line, and a long one cannot follow a
            changing speed. None: every scale.
        changing_lag_frames: with ``changing_ratio``, the speed is also changing where the
            running median of the last this many frames' estimates departs from the profile
            by more than the ratio: a 144-frame median lags a speed that keeps changing by
            about half its window, and may stay flat while the vehicle slows. None: off.
    """

    def __init__(
        self,
        *,
        min_speed: float = 0.5,
        max_speed: float = 2.0,
        count: int = 17,
        when: str = "auto",
        smoothing_frames: int = 1,
        profile_frames: int = 144,
        refine_factors: Sequence[float] = (0.96, 0.98, 1.02, 1.04),
        min_windows: float = 4.0,
        profile: str = "grid",
        alignment: AlignmentProfile | Mapping | None = None,
        shared_distances_gb: float = 2.0,
        stationary_ratio: float = 0.02,
        stationary_window: int = 200,
        keep_grid: bool = False,
        changing_ratio: float | None = 1.10,
        changing_frames: int = 150,
        changing_max_frames: int | None = 48,
        changing_lag_frames: int | None = None,
    ) -> None:
        if when not in WHEN:
            raise ValueError(f"speed_search.when must be one of {WHEN}, got {when!r}")
        if not (isinstance(count, int) and count >= 1):
            raise ValueError(f"speed_search.count must be an int >= 1, got {count!r}")
        if not (min_speed > 0 and max_speed > 0 and math.isfinite(min_speed) and math.isfinite(max_speed)):
            raise ValueError(
                f"speed_search.min_speed and max_speed must be positive, got {min_speed!r} and {max_speed!r}"
            )
        if min_speed > max_speed:
            raise ValueError(f"speed_search.min_speed {min_speed} is above max_speed {max_speed}")
        if count > 1 and min_speed == max_speed:
            raise ValueError(f"speed_search.count={count} hypotheses need min_speed < max_speed")
        if not (isinstance(smoothing_frames, int) and smoothing_frames >= 1):
            raise ValueError(f"speed_search.smoothing_frames must be an int >= 1, got {smoothing_frames!r}")
        self.min_speed, self.max_speed, self.count, self.when = float(min_speed), float(max_speed), count, when
        self.smoothing_frames = smoothing_frames
        if not (isinstance(profile_frames, int) and profile_frames >= 0):
            raise ValueError(f"speed_search.profile_frames must be an int >= 0, got {profile_frames!r}")
        self.profile_frames = profile_frames
        self.refine_factors = relative_speeds(refine_factors, "speed_search.refine_factors")
        if not min_windows >= 0:
            raise ValueError(f"speed_search.min_windows must be >= 0, got {min_windows!r}")
        self.min_windows = float(min_windows)
        if profile not in PROFILES:
            raise ValueError(f"speed_search.profile must be one of {PROFILES}, got {profile!r}")
        self.profile = profile
        if alignment is None:
            alignment = AlignmentProfile()
        elif isinstance(alignment, Mapping):
            alignment = AlignmentProfile(**{str(k): v for k, v in alignment.items()})
        elif not isinstance(alignment, AlignmentProfile):
            raise TypeError(f"speed_search.alignment must be an AlignmentProfile or a mapping, got {alignment!r}")
        self.alignment = alignment
        if not (shared_distances_gb >= 0 and math.isfinite(shared_distances_gb)):
            raise ValueError(f"speed_search.shared_distances_gb must be >= 0, got {shared_distances_gb!r}")
        self.shared_distances_gb = float(shared_distances_gb)
        if not (stationary_ratio >= 0 and math.isfinite(stationary_ratio)):
            raise ValueError(f"speed_search.stationary_ratio must be >= 0, got {stationary_ratio!r}")
        if not (isinstance(stationary_window, int) and stationary_window >= 1):
            raise ValueError(f"speed_search.stationary_window must be an int >= 1, got {stationary_window!r}")
        self.stationary_ratio, self.stationary_window = float(stationary_ratio), stationary_window
        if not isinstance(keep_grid, bool):
            raise ValueError(f"speed_search.keep_grid must be true or false, got {keep_grid!r}")
        self.keep_grid = keep_grid
        if changing_ratio is not None and not (changing_ratio >= 1 and math.isfinite(changing_ratio)):
            raise ValueError(f"speed_search.changing_ratio must be a ratio >= 1 or null, got {changing_ratio!r}")
        if not (isinstance(changing_frames, int) and changing_frames >= 1):
            raise ValueError(f"speed_search.changing_frames must be an int >= 1, got {changing_frames!r}")
        self.changing_ratio = None if changing_ratio is None else float(changing_ratio)
        self.changing_frames = changing_frames
        if changing_max_frames is not None and not (isinstance(changing_max_frames, int) and changing_max_frames >= 1):
            raise ValueError(
                f"speed_search.changing_max_frames must be an int >= 1 or null, got {changing_max_frames!r}"
            )
        self.changing_max_frames = changing_max_frames
        if changing_lag_frames is not None and not (isinstance(changing_lag_frames, int) and changing_lag_frames >= 1):
            raise ValueError(
                f"speed_search.changing_lag_frames must be an int >= 1 or null, got {changing_lag_frames!r}"
            )
        self.changing_lag_frames = changing_lag_frames

    def short_scales(self, sizes: Sequence[int]) -> int | None:
        """How many of the smallest windows (``sizes`` ascending, in frames) verify where the
        speed changes: those of at most ``changing_max_frames``, the finest always. None where
        nothing is left out (every window fits, no limit, no gate, or ``keep_grid``)."""
        if self.changing_ratio is None or self.keep_grid or self.changing_max_frames is None:
            return None
        short = max(1, sum(1 for s in sizes if s <= self.changing_max_frames))
        return short if short < len(sizes) else None

    @property
    def speeds(self) -> tuple[float, ...]:
        """The hypotheses: 1.0 first (when in range), then the others in increasing order."""
        grid = [self.min_speed] if self.count == 1 else np.geomspace(self.min_speed, self.max_speed, self.count)
        others = sorted(float(v) for v in grid if not math.isclose(v, 1.0, rel_tol=1e-9))
        first = [1.0] if self.min_speed <= 1.0 <= self.max_speed else []
        return tuple(first + others)

    def active(self, distance_resampled: bool, n_query: int | None = None, longest_window: int | None = None) -> bool:
        """Whether hypotheses are tried for a pair.

        Args:
            distance_resampled: the pair is matched on distance steps (odometry, GPS).
            n_query: Q query frames, and longest_window: S_max, for the length check
                of "auto" (skipped when not given).
        """
        if self.when == "never":
            return False
        if self.when == "always":
            return True
        if distance_resampled:
            return False
        if n_query is None or longest_window is None:
            return True
        return min(self.speeds) * n_query >= self.min_windows * longest_window

    def check_fits(self, n_query: int, windows: Sequence[int]) -> list[float]:
        """Check the range against the route; the hypotheses too slow for some windows.

        A query at speed v < 1 covers only about v Q reference frames, so it gives
        fewer steps than frames, and windows longer than that are left out of that
        hypothesis (the others still verify it).

        Args:
            n_query: Q query frames (or steps) matched. windows: the window lengths S.

        Returns:
            The hypotheses under which the longest window does not fit.

        Raises:
            ValueError: when not even the shortest window fits the slowest hypothesis.
        """
        slowest = min(self.speeds)
        steps = len(query_steps(n_query, slowest).frames)
        if steps < min(windows):
            raise ValueError(
                f"speed_search.min_speed={self.min_speed} turns the {n_query} query frames into "
                f"{steps} steps, fewer than the shortest window ({min(windows)}); raise min_speed "
                f"or use smaller scales"
            )
        return [v for v in self.speeds if len(query_steps(n_query, v).frames) < max(windows)]

    def __repr__(self) -> str:
        return (f"SpeedSearch(min_speed={self.min_speed}, max_speed={self.max_speed}, "
                f"count={self.count}, when={self.when!r}, profile={self.profile!r})")


def query_steps(n_query: int, speed: float) -> ResampledTraverse:
    """The query resampled to one step per reference frame under a speed hypothesis.

    Args:
        n_query: Q query frames. speed: v reference frames per query frame.

    Returns:
        ResampledTraverse with about v (Q - 1) + 1 steps; ``frames`` (Q',) picks the
        query frame shown at each step.
    """
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed!r}")
    return resample_by_distance(np.arange(n_query, dtype=np.float64) * speed, 1.0, causal=True)


def steps_to_frames(match: Match, steps: ResampledTraverse, speed: float | torch.Tensor) -> Match:
    """A Match over the Q' speed steps -> over the Q query frames, with its speed.

    Each query frame takes the answer of the last step it has reached (the window ending
    there holds no later frame); the reference side is not resampled. The reported speed
    is ``speed`` (a constant, or (Q,) per query frame) times the step match's own (1 for
    equal-speed matching).
    """
    mapped = match_to_frames(Match(match.index, match.cost, match.ranked), steps, None)
    at = steps.step_of_frame.to(match.index.device)
    own = torch.ones_like(mapped.cost, dtype=torch.float64) if match.speed is None else match.speed[at]
    if isinstance(speed, torch.Tensor):
        speed = speed.to(own.device, own.dtype)
    speed_t = torch.where(mapped.index >= 0, own * speed, torch.full_like(own, float("nan")))
    return Match(mapped.index, mapped.cost, mapped.ranked, speed_t)


def best_per_frame(matches: Sequence[Match], smoothing_frames: int = 1) -> tuple[Match, torch.Tensor]:
    """Per query frame, the answer of the hypothesis with the lowest (smoothed) cost.

    Speed changes slowly, so the choice can use the costs of the last
    ``smoothing_frames`` frames (a causal moving mean per hypothesis, over its answered
    frames): a single frame's noise then does not switch the speed. The answer and
    its confidence are the chosen hypothesis's own at that frame.

    Args:
        matches: one Match over the same Q frames per hypothesis (ties: the first).
        smoothing_frames: W >= 1 frames of the causal mean (1: this frame's cost only).

    Returns:
        The combined Match, and (Q,) long the index of the winning hypothesis.
    """
    if not matches:
        raise ValueError("best_per_frame needs at least one Match")
    if not (isinstance(smoothing_frames, int) and smoothing_frames >= 1):
        raise ValueError(f"smoothing_frames must be an int >= 1, got {smoothing_frames!r}")
    cost = torch.stack([m.cost for m in matches])  # [V, Q]
    score = cost if smoothing_frames == 1 else _causal_mean(cost, smoothing_frames)
    score = torch.where(torch.isfinite(cost), score, torch.full_like(score, float("inf")))
    best = score.argmin(0)  # first on ties
    pick = best[None]

    def take(x: torch.Tensor) -> torch.Tensor:
        return x.gather(0, pick).squeeze(0)

    index = take(torch.stack([m.index for m in matches]))
    out_cost = take(cost)
    speeds = [m.speed if m.speed is not None else torch.full_like(m.cost, float("nan"), dtype=torch.float64)
              for m in matches]
    speed = take(torch.stack(speeds))
    ranked = None
    if all(m.ranked is not None for m in matches):
        stacked = torch.stack([m.ranked for m in matches])  # [V, Q, K]
        ranked = stacked.gather(0, best[None, :, None].expand(1, *stacked.shape[1:])).squeeze(0)
    return Match(index, out_cost, ranked, speed), best


def _causal_mean(cost: torch.Tensor, window: int) -> torch.Tensor:
    """(V, Q) -> (V, Q) mean of the finite costs of frames f - W + 1 .. f (+inf if none)."""
    finite = torch.isfinite(cost)
    val = torch.where(finite, cost, torch.zeros_like(cost)).double()
    csum = torch.nn.functional.pad(val.cumsum(1), (1, 0))  # [V, Q + 1]
    ccnt = torch.nn.functional.pad(finite.double().cumsum(1), (1, 0))
    hi = torch.arange(1, cost.shape[1] + 1, device=cost.device)
    lo = (hi - window).clamp(min=0)
    total = csum[:, hi] - csum[:, lo]
    count = ccnt[:, hi] - ccnt[:, lo]
    mean = total / count.clamp(min=1)
    return torch.where(count > 0, mean, torch.full_like(mean, float("inf"))).to(cost.dtype)


def common_scale_counts(
    steps: Sequence[ResampledTraverse | None], n_query: int, sizes: Sequence[int], anchor: str
) -> torch.Tensor:
    """Per query frame, how many scales fit around it under every hypothesis.

    A faster hypothesis repeats query frames, so more of its windows fit early in the
    route; comparing its answers with a slower one's at the same frame would pit a
    fuller hierarchy against a partial one. Capping every hypothesis at the scales that
    fit under all of them keeps the comparison fair.

    Args:
        steps: per hypothesis its query resampling (None: the frames as they are).
        n_query: Q query frames. sizes: the window lengths, smallest first.
        anchor: "end" or "center" (the matcher's anchor).

    Returns:
        (Q,) long: the number of smallest scales whose window fits at every frame.
    """
    from mspr_torch.matching.single_scale import anchor_offset

    frames = torch.arange(n_query)
    count = torch.full((n_query,), len(sizes), dtype=torch.long)
    for st in steps:
        at = frames if st is None else st.step_of_frame  # the step showing each frame
        n = n_query if st is None else st.frames.numel()
        fits = torch.zeros(n_query, dtype=torch.long)
        for s in sizes:
            w = at - anchor_offset(s, anchor)
            fits += ((w >= 0) & (w + s <= n)).long()
        count = torch.minimum(count, fits)
    return count


def speed_profile(speed: torch.Tensor, window: int, skip: torch.Tensor | None = None) -> torch.Tensor:
    """A smooth speed profile from per-frame speed estimates (e.g. each frame's best hypothesis).

    A causal running median (the lower middle value) over the last ``window`` frames
    (on log speed, ignoring NaN), so single-frame outliers do not move it and a robot could compute it online;
    frames before the first estimate take the first one, and 1.0 when there is none.

    Args:
        speed: (Q,) float speeds, NaN where unknown.
        window: W >= 1 frames of the running median.
        skip: optional (Q,) bool frames left out (e.g. where the vehicle stands still): the
            window counts the other frames only, and a skipped frame takes the previous value.

    Returns:
        (Q,) float64 positive speeds.
    """
    if not (isinstance(window, int) and window >= 1):
        raise ValueError(f"window must be an int >= 1, got {window!r}")
    if skip is not None:
        keep = ~skip.cpu()
        if keep.shape != speed.shape:
            raise ValueError(f"skip must have the shape of speed {tuple(speed.shape)}, got {tuple(keep.shape)}")
        if not bool(keep.any()):
            return torch.ones(speed.numel(), dtype=torch.float64)
        kept = speed_profile(speed.cpu()[keep], window)
        return kept[(keep.long().cumsum(0) - 1).clamp(min=0)]
    log_v = torch.log(speed.double().cpu())
    n = log_v.numel()
    out = torch.full((n,), float("nan"), dtype=torch.float64)
    for f in range(n):  # Q medians of W values: cheap next to matching
        vals = log_v[max(0, f - window + 1) : f + 1]
        vals = vals[torch.isfinite(vals)]
        if vals.numel():
            out[f] = vals.median()
    known = torch.isfinite(out)
    if not bool(known.any()):
        return torch.ones(n, dtype=torch.float64)
    out[: int(torch.nonzero(known)[0])] = out[known][0]
    return torch.exp(out)


def speed_changing(
    profile: torch.Tensor, ratio: float, window: int, settle: int = 0, recent: torch.Tensor | None = None
) -> torch.Tensor:
    """Where a speed profile is changing: its range over the last ``window`` frames exceeds ``ratio``,
    or (given ``recent``) the recent speed departs from it by more than ``ratio``.

    Args:
        profile: (Q,) positive speeds (e.g. :func:`speed_profile`).
        ratio: the largest over the smallest speed of the window (>= 1).
        window: W frames, the frame itself and the W - 1 before it (causal).
        settle: frames before this one are never changing and do not count in the range
            (a running median moves while its window fills, whatever the speed).
        recent: optional (Q,) positive speeds over fewer frames (e.g. :func:`speed_profile`
            of the same estimates over a shorter window): where ``max(recent / profile,
            profile / recent)`` exceeds ``ratio``, the profile lags the speed.

    Returns:
        (Q,) bool.
    """
    v = profile.double().cpu()
    if v.ndim != 1:
        raise ValueError(f"profile must be a (Q,) tensor, got {tuple(v.shape)}")
    if recent is not None and recent.shape != v.shape:
        raise ValueError(f"recent must have the profile's shape {tuple(v.shape)}, got {tuple(recent.shape)}")
    out = torch.zeros(v.numel(), dtype=torch.bool)
    settle = max(0, int(settle))
    if v.numel() <= settle:
        return out
    s = v[settle:]
    padded = torch.cat([s[:1].expand(window - 1), s])  # the first settled value before it: no range there
    hi = torch.nn.functional.max_pool1d(padded[None, None], window, 1)[0, 0]
    lo = -torch.nn.functional.max_pool1d(-padded[None, None], window, 1)[0, 0]
    out[settle:] = hi > ratio * lo
    if recent is not None:
        r = recent.double().cpu()[settle:]
        out[settle:] |= (r > ratio * s) | (s > ratio * r)
    return out


def query_steps_along(speed: torch.Tensor, hold: torch.Tensor | None = None) -> ResampledTraverse:
    """The query resampled to one step per reference frame along a varying speed profile.

    Args:
        speed: (Q,) positive speeds, reference frames per query frame at each frame.
        hold: optional (Q,) bool, frames where the vehicle stands still
            (:func:`~mspr_torch.matching.stationary.stops_to_hold`): each takes the
            previous frame's position, so it is answered at the same step.

    Returns:
        ResampledTraverse of the query: the pseudo-distance of frame f is the sum of the
        speeds of frames 0 .. f - 1 (the moves into held frames left out), resampled
        every reference frame.
    """
    v = speed.double().cpu()
    if v.ndim != 1 or not bool((v > 0).all()):
        raise ValueError("speed must be a (Q,) tensor of positive speeds")
    moves = v[:-1]
    if hold is not None:
        held = hold.cpu()
        if held.shape != v.shape or held.dtype != torch.bool:
            raise ValueError(f"hold must be a ({v.numel()},) bool tensor, got {held.dtype} {tuple(held.shape)}")
        moves = torch.where(held[1:], 0.0, moves)
    distance = torch.cat([v.new_zeros(1), moves.cumsum(0)])
    return resample_by_distance(distance.numpy(), 1.0, causal=True)


def interpolated_speed(matches: Sequence[Match], speeds: Sequence[float]) -> torch.Tensor:
    """Per query frame, the speed between grid points where the cost is lowest.

    The costs of the best hypothesis and its two neighbours on the (log) speed grid are
    fitted with a parabola, whose vertex is the estimate (clamped between the
    neighbours); at the ends of the grid or next to unanswered hypotheses it is the
    best grid speed itself.

    Args:
        matches: one Match over the same Q frames per hypothesis.
        speeds: the hypotheses' speeds, in the order of ``matches``.

    Returns:
        (Q,) float64 speeds; NaN where no hypothesis answered.
    """
    if len(matches) != len(speeds) or not matches:
        raise ValueError(f"need one speed per Match, got {len(speeds)} speeds for {len(matches)} matches")
    order = sorted(range(len(speeds)), key=lambda i: speeds[i])
    x = torch.log(torch.tensor([speeds[i] for i in order], dtype=torch.float64))  # [V]
    cost = torch.stack([matches[i].cost.double().cpu() for i in order])  # [V, Q]
    n_v, n_q = cost.shape
    best = cost.argmin(0)  # [Q]
    cols = torch.arange(n_q)
    out = x[best].clone()
    inner = (best > 0) & (best < n_v - 1)
    lo, hi = (best - 1).clamp(min=0), (best + 1).clamp(max=n_v - 1)
    c0, c1, c2 = cost[lo, cols], cost[best, cols], cost[hi, cols]
    x0, x1, x2 = x[lo], x[best], x[hi]
    ok = inner & torch.isfinite(c0) & torch.isfinite(c1) & torch.isfinite(c2)
    num = (x1 - x0) ** 2 * (c1 - c2) - (x1 - x2) ** 2 * (c1 - c0)
    den = (x1 - x0) * (c1 - c2) - (x1 - x2) * (c1 - c0)
    ok &= den.abs() > 1e-12
    vertex = x1 - 0.5 * num / torch.where(ok, den, torch.ones_like(den))
    out = torch.where(ok, torch.minimum(torch.maximum(vertex, x0), x2), out)
    out = torch.where(torch.isfinite(c1), out, torch.full_like(out, float("nan")))
    return torch.exp(out)
