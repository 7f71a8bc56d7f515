"""Training the arrays: negatives, blocked folds, cross-validation, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sklearn.svm import SVC

from mspr_torch.svm import SVMSettings, check_trainable, cut_segments, fold_masks, negative_segments, train_array


def test_adjacent_negatives_are_the_n_nearest_segments():
    for n_seg in (2, 3, 12, 31):
        for n_adjacent in (1, 4, 9, 40):
            for j in range(n_seg):
                got = negative_segments(j, n_seg, "adjacent", n_adjacent)
                # the definition: every other segment ranked by (|k - j|, k), the first N taken
                others = [k for k in range(n_seg) if k != j]
                want = sorted(sorted(others, key=lambda k: (abs(k - j), k))[:n_adjacent])
                assert got == want, (n_seg, n_adjacent, j)
                assert negative_segments(j, n_seg, "all", n_adjacent) == others


def test_folds_hold_out_one_consecutive_block_of_every_segment():
    seg = cut_segments(31, 10)  # 10, 10, 11 frames
    masks = fold_masks(seg.labels.numpy(), seg.n_segments, 3)
    assert np.logical_or.reduce(masks).all() and sum(m.sum() for m in masks) == 31  # a partition
    for m in masks:
        for j in range(seg.n_segments):
            held = np.flatnonzero(m & (seg.labels.numpy() == j))
            assert len(held) >= 3 and (np.diff(held) == 1).all()  # one block per segment


def test_cross_validation_picks_the_width_that_separates_segments():
    # segments that differ in one direction only: a very wide kernel cannot tell them apart
    rng = np.random.default_rng(0)
    x = np.zeros((60, 4))
    x[:, 0] = np.repeat(np.arange(6), 10) * 3.0
    x += rng.normal(scale=0.3, size=x.shape)
    x = torch.from_numpy(x - x.mean(0))
    array = train_array(x, cut_segments(60, 10), SVMSettings(scales=(10,), c_grid=(10.0,), gamma_grid=(1e-4, 1.0)))
    assert array.gamma_multiple == 1.0 and array.cv_accuracy > 0.95


def test_segments_shorter_than_the_folds_name_the_scale():
    settings = SVMSettings(scales=(2, 4), cv_folds=3)
    with pytest.raises(ValueError, match=r"scale s2: segment 0 has 2 frames, fewer than the 3 cross-validation folds"):
        check_trainable(cut_segments(20, 2, name="s2"), settings)
    # one grid point needs no cross-validation: short segments are then fine
    check_trainable(cut_segments(20, 2), SVMSettings(scales=(2,), c_grid=(1.0,), gamma_grid=(1.0,)))


def test_a_single_segment_names_the_scale():
    with pytest.raises(ValueError, match=r"scale s30: a single segment \(40 units\) leaves its SVM no negatives"):
        train_array(torch.randn(40, 3), cut_segments(40, 30, name="s30"), SVMSettings(scales=(30,)))


def test_remainders_join_or_form_segments():
    assert cut_segments(23, 10).ends.tolist() == [10, 23]  # 3 < 5: joins the last segment
    assert cut_segments(26, 10).ends.tolist() == [10, 20, 26]  # 6 >= 5: a segment of its own
    with pytest.raises(ValueError, match="scale s50: segments of 50 units are longer than the traverse"):
        cut_segments(40, 50)


@pytest.mark.parametrize("bad,match", [
    ({"scales": (20, 10)}, "strictly increasing"),
    ({"negatives": "some"}, "svm.negatives must be one of"),
    ({"cv_folds": 1}, "svm.cv_folds must be an int >= 2"),
    ({"scales": (2.5,)}, "in frames must be integers"),
    ({"score": "votes"}, "svm.score must be one of"),
])
def test_bad_settings_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        SVMSettings(**bad)


def test_direct_libsvm_fits_are_svcs_to_the_bit(monkeypatch):
    """The arrays' fits skip SVC.fit's checks; support vectors, dual coefficients and
    intercepts must be exactly what SVC gives, over sizes, widths and imbalances."""
    from mspr_torch.svm import training

    assert training._libsvm_fit is not None  # the fast path is what runs here
    rng = np.random.default_rng(0)
    for trial in range(12):
        n, p = int(rng.integers(20, 300)), int(rng.integers(2, 80))
        x = rng.normal(size=(n, p))
        y = (rng.random(n) < rng.choice([0.1, 0.5])).astype(np.int64)
        y[0], y[1] = 1, 0
        c, gamma = float(rng.choice([1.0, 10.0])), float(rng.choice([0.01, 0.1, 1.0])) / p
        fast = training._fit_one(x, y, c, gamma, 200)
        svc = SVC(C=c, kernel="rbf", gamma=gamma).fit(x, y)
        assert np.array_equal(fast[0], svc.support_vectors_), trial
        assert np.array_equal(fast[1], svc.dual_coef_[0]), trial
        assert fast[2] == float(svc.intercept_[0]), trial
    with pytest.raises(ValueError, match="positives and negatives"):
        training._fit_one(x, np.ones(n, np.int64), 1.0, 0.1, 200)
