"""Train one scale's array of SVMs on the reference traverse (libsvm through scikit-learn).

Segment j's SVM is an RBF :class:`sklearn.svm.SVC` with the frames of segment j as
positives and, as negatives, the frames of every other segment (``negatives: all``,
Chen et al. 2014) or of the N nearest segments (``adjacent``, the RatSLAM review: one
cannot train every SVM on the whole map). C and gamma are chosen per scale by a blocked
cross-validation on the reference alone: each segment's frames are cut into K
consecutive blocks and fold f holds out block f of every segment (neighbouring frames
are near duplicates, so random folds would leak); the score is the fraction of held-out
frames whose highest decision value is their own segment's SVM. The query is never
seen here.

With ``score: probability`` a sigmoid p = 1 / (1 + exp(A f + B)) is fitted per scale on
the held-out decision values of the chosen (C, gamma) (Platt scaling without libsvm's
internal five-fold refit, which scikit-learn 1.9 deprecates).
"""

from __future__ import annotations

import logging
import time

import numpy as np
import sklearn
import torch
from joblib import Parallel, delayed
from sklearn.linear_model import LogisticRegression
from sklearn.svm import SVC

from mspr_torch.svm.arrays import SVMArray
from mspr_torch.svm.segments import Segments
from mspr_torch.svm.settings import SVMSettings

log = logging.getLogger(__name__)


def negative_segments(j: int, n_segments: int, negatives: str, n_adjacent: int) -> list[int]:
    """The segments whose frames are segment j's negatives.

    "all": every other segment. "adjacent": the ``n_adjacent`` segments nearest to j
    (by |k - j|, the lower index first on ties; near an end they all lie on one side).
    """
    if negatives == "all":
        return [k for k in range(n_segments) if k != j]
    if negatives != "adjacent":
        raise ValueError(f"negatives must be 'all' or 'adjacent', got {negatives!r}")
    # outward from j, the lower side first at each distance: O(N) instead of a sort of every
    # segment, which a 3,576-frame route at 10 frames a segment paid 19 x 358 times per array
    taken, d = [], 1
    want = min(n_adjacent, n_segments - 1)
    while len(taken) < want:
        for k in (j - d, j + d):
            if 0 <= k < n_segments and len(taken) < want:
                taken.append(k)
        d += 1
    return sorted(taken)


def check_trainable(segments: Segments, settings: SVMSettings) -> None:
    """ValueError naming the scale unless its segments can be trained and cross-validated."""
    if segments.n_segments < 2:
        raise ValueError(
            f"scale {segments.name}: a single segment ({int(segments.lengths[0])} units) leaves its SVM "
            f"no negatives; use a shorter segment length than {segments.size} or a longer reference"
        )
    if settings.needs_cv or settings.score == "probability":
        short = int(torch.argmin(segments.lengths))
        if int(segments.lengths[short]) < settings.cv_folds:
            raise ValueError(
                f"scale {segments.name}: segment {short} has {int(segments.lengths[short])} frames, fewer than "
                f"the {settings.cv_folds} cross-validation folds need (one held-out block per fold); use longer "
                f"segments or fewer svm.cv_folds"
            )


def train_array(features: torch.Tensor, segments: Segments, settings: SVMSettings) -> SVMArray:
    """Choose (C, gamma) by cross-validation on the reference, then train the array.

    Args:
        features: (R, P) reference features (index space of ``segments``).
        segments: the scale's reference segments, labels (R,).
        settings: the SVM settings (negatives, grids, folds, score, n_jobs).

    Returns:
        The SVMArray, one SVM per segment, on CPU in float64.

    Raises:
        ValueError: a single segment, a segment shorter than the folds, or features
            not (R, P) with R = the segments' length (naming the scale).
    """
    if features.ndim != 2 or features.shape[0] != segments.labels.numel():
        raise ValueError(
            f"scale {segments.name}: features must be ({segments.labels.numel()}, P), got {tuple(features.shape)}"
        )
    check_trainable(segments, settings)
    if not bool(torch.isfinite(features).all()):
        raise ValueError(f"scale {segments.name}: reference features hold NaN or inf")
    x = features.detach().to("cpu", torch.float64).numpy()
    labels = segments.labels.numpy()
    gamma_unit = 1.0 / (x.shape[1] * float(x.var()) or 1.0)
    start = time.perf_counter()
    jobs = _training_sets(labels, segments.n_segments, settings)
    c, g, acc, held = settings.grid[0][0], settings.grid[0][1], float("nan"), None
    if settings.needs_cv or settings.score == "probability":
        c, g, acc, held = _cross_validate(x, labels, jobs, gamma_unit, settings)
    array = _fit_array(x, jobs, c, g * gamma_unit, settings, np.ones(len(x), bool))
    array = SVMArray(array.support, array.dual, array.owner, array.intercept, array.gamma,
                     c=c, gamma_multiple=g, cv_accuracy=acc)
    if settings.score == "probability":
        a, b = _platt(*held)
        n = array.n_svms
        array = SVMArray(array.support, array.dual, array.owner, array.intercept, array.gamma,
                         torch.full((n,), a, dtype=torch.float64), torch.full((n,), b, dtype=torch.float64),
                         c=c, gamma_multiple=g, cv_accuracy=acc)
    log.info("scale %s: %d SVMs, %d support vectors, C=%g gamma=%g x unit (held-out accuracy %.3f), %.1f s",
             segments.name, array.n_svms, array.support.shape[0], c, g, acc, time.perf_counter() - start)
    return array


def fold_masks(labels: np.ndarray, n_segments: int, folds: int) -> list[np.ndarray]:
    """(R,) bool held-out masks: fold f holds block f of every segment's consecutive frames."""
    masks = [np.zeros(len(labels), bool) for _ in range(folds)]
    for j in range(n_segments):
        idx = np.flatnonzero(labels == j)
        for f, block in enumerate(np.array_split(idx, folds)):
            masks[f][block] = True
    return masks


def _cross_validate(x, labels, jobs, gamma_unit, settings):
    """Best (C, gamma multiple, accuracy) and the chosen point's held-out (decisions, targets)."""
    n_segments = len(jobs)
    masks = fold_masks(labels, n_segments, settings.cv_folds)
    best = None
    for c, g in settings.grid:
        correct, decisions, targets = 0, [], []
        for held in masks:
            array = _fit_array(x, jobs, c, g * gamma_unit, settings, ~held)
            f = array.decision(torch.from_numpy(x[held])).numpy()  # (h, n)
            correct += int((f.argmax(1) == labels[held]).sum())
            decisions.append(f)
            targets.append(labels[held][:, None] == np.arange(n_segments)[None])
        acc = correct / len(x)
        log.debug("C=%g gamma=%g x unit: held-out accuracy %.3f", c, g, acc)
        if best is None or acc > best[2]:  # ties keep the earlier, smaller C and gamma
            best = (c, g, acc, (np.concatenate(decisions), np.concatenate(targets)))
    return best


def _training_sets(labels: np.ndarray, n_segments: int, settings: SVMSettings) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per segment j: (frames, positive), the (R_j,) ascending frame indices of segment j and of
    its negative segments, and (R_j,) int64 1 where the frame is segment j's.

    Computed once per array: every fold and grid point trains on a subset of the same frames.
    """
    sets = []
    for j in range(n_segments):
        neg = negative_segments(j, n_segments, settings.negatives, settings.n_adjacent)
        frames = np.flatnonzero(np.isin(labels, [j, *neg]))
        sets.append((frames, (labels[frames] == j).astype(np.int64)))
    return sets


def _fit_array(x, jobs, c, gamma, settings, train_mask) -> SVMArray:
    """Fit every segment's SVM on its training set's frames in ``train_mask``.

    ``jobs``: :func:`_training_sets`, one per segment.
    """
    n_segments = len(jobs)
    run = Parallel(n_jobs=settings.n_jobs) if settings.n_jobs != 1 else None

    def tasks():
        for frames, positive in jobs:
            keep = train_mask[frames]
            yield x[frames[keep]], positive[keep]

    if run is not None:
        fits = run(delayed(_fit_one)(xj, yj, c, gamma, settings.cache_size_mb) for xj, yj in tasks())
    else:
        # the inputs are checked once above; per-fit validation was a quarter of the time
        with sklearn.config_context(assume_finite=True, skip_parameter_validation=True):
            fits = [_fit_one(xj, yj, c, gamma, settings.cache_size_mb) for xj, yj in tasks()]
    support = torch.from_numpy(np.concatenate([f[0] for f in fits]))
    dual = torch.from_numpy(np.concatenate([f[1] for f in fits]))
    owner = torch.repeat_interleave(torch.arange(n_segments), torch.tensor([len(f[1]) for f in fits]))
    intercept = torch.tensor([f[2] for f in fits], dtype=torch.float64)
    return SVMArray(support, dual, owner, intercept, torch.full((n_segments,), gamma, dtype=torch.float64), c=c)


def _fit_one(x: np.ndarray, y: np.ndarray, c: float, gamma: float, cache_size_mb: float):
    """One binary SVC -> (support vectors, dual coefficients, intercept); positives are 1."""
    if _libsvm_fit is not None:
        return _fit_one_libsvm(x, y, c, gamma, cache_size_mb)
    svc = SVC(C=c, kernel="rbf", gamma=gamma, cache_size=cache_size_mb).fit(x, y)
    # classes_ is [0, 1], so a positive decision value means "in this segment"
    return svc.support_vectors_, svc.dual_coef_[0].copy(), float(svc.intercept_[0])


def _fit_one_libsvm(x: np.ndarray, y: np.ndarray, c: float, gamma: float, cache_size_mb: float):
    """:func:`_fit_one` through scikit-learn's libsvm binding, without ``SVC.fit``'s checks.

    The arrays fit thousands of small SVMs (about 100 frames each), and ``SVC.fit``'s
    input checks took three quarters of each fit. The inputs are checked once per array
    in :func:`train_array`; the result is SVC's to the last bit (``tests/svm``).
    """
    if len(np.unique(y)) != 2:
        raise ValueError(f"an SVM needs positives and negatives, got labels {np.unique(y).tolist()}")
    _libsvm_quiet(0)  # libsvm prints its progress unless told otherwise (SVC.fit does the same)
    out = _libsvm_fit(
        np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(y, dtype=np.float64),
        svm_type=0, kernel="rbf", C=float(c), gamma=float(gamma), tol=1e-3, cache_size=float(cache_size_mb),
    )
    support_vectors, dual, intercept = out[1], out[3], out[4]
    # libsvm's raw coefficients are signed for class 0; SVC flips them for two classes
    return support_vectors, -dual[0], -float(intercept[0])


try:  # scikit-learn's own binding of libsvm (what SVC.fit calls); SVC itself without it
    from sklearn.svm._libsvm import fit as _libsvm_fit
    from sklearn.svm._libsvm import set_verbosity_wrap as _libsvm_quiet
except ImportError:  # pragma: no cover - a scikit-learn that moved them
    _libsvm_fit = _libsvm_quiet = None


def _platt(decisions: np.ndarray, targets: np.ndarray) -> tuple[float, float]:
    """(A, B) of p = 1 / (1 + exp(A f + B)) fitted to held-out decision values f."""
    lr = LogisticRegression(C=1e6).fit(decisions.reshape(-1, 1), targets.reshape(-1).astype(int))
    return -float(lr.coef_[0, 0]), -float(lr.intercept_[0])
