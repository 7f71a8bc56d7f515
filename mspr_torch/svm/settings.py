"""Settings of the SVM arrays (Chen, Jacobson, Milford et al., ICRA 2014): one record.

Every choice the 2014 paper and the RatSLAM review leave open is a field here, so
``conf/svm/default.yaml`` (measured defaults) and ``conf/svm/paper.yaml`` (the
paper as written) differ only in values. See ``docs/svm.md`` for the measurements.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

UNITS = ("frames", "metres")
NEGATIVES = ("all", "adjacent")
SCORES = ("positive", "decision", "probability", "relative")
AGGREGATIONS = ("mean", "aligned")
QUERY_SEGMENTS = ("disjoint", "sliding")
FINEST = ("copy", "share")


@dataclass(frozen=True)
class SVMSettings:
    """How the arrays are cut, trained and read.

    Attributes:
        scales: segment length of each scale, finest first, strictly increasing (frames
            or metres, see ``unit``); the 2014 paper uses 200, 400, 600 m.
        unit: "frames" or "metres" (metres need distance on both traverses or the
            reference; they become index units through the sequence index space).
        negatives: "all" (2014: every other segment's frames) or "adjacent" (the review:
            the ``n_adjacent`` nearest segments, so training does not grow with the map).
        n_adjacent: N, how many neighbouring segments give negatives with "adjacent".
        c_grid: soft-margin C values tried by cross-validation.
        gamma_grid: RBF widths tried, as multiples of 1 / (P * var(reference features))
            (scikit-learn's "scale" width), so one grid suits any feature size.
        cv_folds: K, folds of the blocked cross-validation on the reference (each
            segment's frames cut into K consecutive blocks); a single grid point skips it.
        score: per-frame raw score: "positive" (the decision value's positive part),
            "decision" (decision values averaged over the window, then the positive part),
            "probability" (Platt-scaled, zero where the decision value is negative) or
            "relative" (max(0, 1 + f_j - max_k f_k): firing relative to the frame's best SVM,
            in margin units; robust to a condition change that lowers all decision values).
        aggregation: "mean" (the paper: a window's per-frame scores consolidated into one
            vector over segments) or "aligned" (each window frame scored by the SVM of the
            segment its aligned reference frame lies in; hypotheses at frame resolution).
        query_segments: "disjoint" (the paper: consecutive query segments of the finest
            length, each frame answered by its segment) or "sliding" (a window ending at
            every query frame, like the sequence methods' ``anchor: end``).
        finest: Eq. 3 with "mean": "copy" (a coarse segment's score supports every fine
            segment it covers) or "share" (shared among them, so every scale's firing sums
            to one over the finest segments and scales weigh alike in Eq. 5).
        n_jobs: joblib workers training the SVMs of one array (1: in process).
        cache_size_mb: libsvm's kernel cache per SVM.
    """

    scales: Sequence[float] = (10, 20, 30)
    unit: str = "frames"
    negatives: str = "adjacent"
    n_adjacent: int = 9
    c_grid: Sequence[float] = (1.0, 10.0)
    gamma_grid: Sequence[float] = (0.25, 1.0, 4.0)
    cv_folds: int = 3
    score: str = "relative"
    aggregation: str = "aligned"
    query_segments: str = "disjoint"
    finest: str = "share"
    n_jobs: int = 1
    cache_size_mb: float = 200.0

    def __post_init__(self) -> None:
        scales = tuple(float(s) for s in self.scales)
        if not scales or any(not (math.isfinite(s) and s > 0) for s in scales):
            raise ValueError(f"svm.scales must be positive segment lengths, got {list(self.scales)}")
        if any(b <= a for a, b in zip(scales, scales[1:])):
            raise ValueError(f"svm.scales must be strictly increasing (finest first), got {list(self.scales)}")
        for name, value, allowed in (
            ("unit", self.unit, UNITS), ("negatives", self.negatives, NEGATIVES),
            ("score", self.score, SCORES), ("aggregation", self.aggregation, AGGREGATIONS),
            ("query_segments", self.query_segments, QUERY_SEGMENTS), ("finest", self.finest, FINEST),
        ):
            if value not in allowed:
                raise ValueError(f"svm.{name} must be one of {allowed}, got {value!r}")
        if self.unit == "frames" and any(s != int(s) for s in scales):
            raise ValueError(f"svm.scales in frames must be integers, got {list(self.scales)}")
        if isinstance(self.n_adjacent, bool) or int(self.n_adjacent) != self.n_adjacent or self.n_adjacent < 1:
            raise ValueError(f"svm.n_adjacent must be an int >= 1, got {self.n_adjacent!r}")
        for name, grid in (("c_grid", self.c_grid), ("gamma_grid", self.gamma_grid)):
            values = tuple(float(v) for v in grid)
            if not values or any(not (math.isfinite(v) and v > 0) for v in values):
                raise ValueError(f"svm.{name} must hold positive numbers, got {list(grid)}")
            object.__setattr__(self, name, values)
        if isinstance(self.cv_folds, bool) or int(self.cv_folds) != self.cv_folds or self.cv_folds < 2:
            raise ValueError(f"svm.cv_folds must be an int >= 2, got {self.cv_folds!r}")
        object.__setattr__(self, "scales", scales)
        object.__setattr__(self, "n_adjacent", int(self.n_adjacent))
        object.__setattr__(self, "cv_folds", int(self.cv_folds))
        object.__setattr__(self, "n_jobs", int(self.n_jobs))

    @property
    def grid(self) -> list[tuple[float, float]]:
        """The (C, gamma multiple) pairs cross-validation tries, C first."""
        return [(c, g) for c in self.c_grid for g in self.gamma_grid]

    @property
    def needs_cv(self) -> bool:
        """Whether there is more than one grid point to choose from."""
        return len(self.grid) > 1
