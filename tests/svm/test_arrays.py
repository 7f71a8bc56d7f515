"""The torch decision function of stored SVM arrays against scikit-learn's SVC."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from sklearn.svm import SVC

from mspr_torch.svm import SVMArray, SVMSettings, cut_segments, negative_segments, train_array

R, P = 60, 8


def _route(seed=0):
    """(R, P) features drifting along a route, so neighbouring segments look alike."""
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.normal(scale=0.4, size=(R, P)), axis=0)
    return torch.from_numpy(walk + rng.normal(scale=0.2, size=(R, P)))


@pytest.mark.parametrize("negatives", ["all", "adjacent"])
def test_decisions_equal_svc_decision_function(negatives):
    x = _route()
    settings = SVMSettings(scales=(10,), negatives=negatives, n_adjacent=2, c_grid=(3.0,), gamma_grid=(1.0,))
    seg = cut_segments(R, 10)
    array = train_array(x, seg, settings)
    gamma = float(array.gamma[0])
    query = _route(seed=1)
    got = array.decision(query)
    xn, qn, labels = x.numpy(), query.numpy(), seg.labels.numpy()
    for j in range(seg.n_segments):  # one SVC per segment, trained here independently
        rows = np.isin(labels, [j, *negative_segments(j, seg.n_segments, negatives, 2)])
        svc = SVC(C=3.0, kernel="rbf", gamma=gamma).fit(xn[rows], (labels[rows] == j).astype(int))
        np.testing.assert_allclose(got[:, j].numpy(), svc.decision_function(qn), rtol=1e-9, atol=1e-9)
        assert int((array.owner == j).sum()) == svc.support_vectors_.shape[0]


def test_reloaded_state_gives_the_same_decisions_weights_only():
    x = _route()
    array = train_array(x, cut_segments(R, 10), SVMSettings(scales=(10,), c_grid=(1.0, 10.0), gamma_grid=(0.5, 2.0)))
    buffer = io.BytesIO()
    torch.save({"svm_arrays": {"s10-x": array.state()}}, buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)["svm_arrays"]["s10-x"]
    again = SVMArray.from_state(state)
    query = _route(seed=2)
    assert torch.equal(again.decision(query), array.decision(query))
    assert (again.c, again.gamma_multiple, again.cv_accuracy) == (array.c, array.gamma_multiple, array.cv_accuracy)
    # float32 features give the same decisions up to float32 rounding of the inputs
    assert torch.allclose(again.decision(query.float()), array.decision(query), atol=1e-5)


def test_separable_toy_problem_has_the_support_vectors_of_svc():
    # two well-separated clusters per segment: a hard margin with few support vectors
    rng = np.random.default_rng(4)
    centres = np.repeat(np.eye(3) * 6, 8, axis=0)  # (24, 3), 3 segments of 8
    x = torch.from_numpy(centres + rng.normal(scale=0.3, size=centres.shape))
    seg = cut_segments(24, 8)
    array = train_array(x, seg, SVMSettings(scales=(8,), negatives="all", c_grid=(1e3,), gamma_grid=(1.0,)))
    for j in range(3):
        svc = SVC(C=1e3, gamma=float(array.gamma[j])).fit(x.numpy(), (seg.labels.numpy() == j).astype(int))
        mine = array.support[array.owner == j].numpy()
        assert sorted(map(tuple, mine.round(12))) == sorted(map(tuple, svc.support_vectors_.round(12)))
    pred = array.decision(x).argmax(1)
    assert torch.equal(pred, seg.labels)


def test_state_of_another_format_is_refused():
    with pytest.raises(ValueError, match="format 0"):
        SVMArray.from_state({"format": 0})


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_decisions_on_cuda_equal_cpu():
    x = _route()
    array = train_array(x, cut_segments(R, 10), SVMSettings(scales=(10,), c_grid=(3.0,), gamma_grid=(1.0,)))
    query = _route(seed=3)
    assert torch.allclose(array.decision(query.cuda()).cpu(), array.decision(query), atol=1e-10)


def test_banded_blocks_over_many_svms_give_the_plain_sum():
    """Many SVMs whose vectors come from the frames near their own, as adjacent negatives
    give, in blocks of consecutive SVMs: against the formula summed vector by vector. SVM 0
    also holds one far frame (its block's vector range spans the route), SVM 20 none."""
    g = torch.Generator().manual_seed(5)
    n_frames, n_svms = 400, 45
    frames = torch.randn(n_frames, 6, dtype=torch.float64, generator=g)
    rows, owner = [], []
    for j in range(n_svms):
        if j == 20:
            continue
        centre = j * n_frames // n_svms
        near = torch.randint(max(0, centre - 40), min(n_frames, centre + 40), (12,), generator=g)
        rows.append(near)
        owner.append(torch.full((12,), j))
    rows.append(torch.tensor([n_frames - 1]))
    owner.append(torch.tensor([0]))
    rows, owner = torch.cat(rows), torch.cat(owner)
    order = torch.sort(owner, stable=True).indices  # stored SVM by SVM
    rows, owner = rows[order], owner[order]
    gamma = torch.where(torch.arange(n_svms) % 7 == 3, 0.3, 0.05).to(torch.float64)
    array = SVMArray(frames[rows], torch.randn(rows.numel(), dtype=torch.float64, generator=g), owner,
                     torch.randn(n_svms, dtype=torch.float64, generator=g), gamma)
    x = torch.randn(17, 6, dtype=torch.float64, generator=g)
    want = array.intercept[None].repeat(17, 1)
    for i in range(rows.numel()):
        j = int(owner[i])
        want[:, j] += array.dual[i] * torch.exp(-gamma[j] * ((x - array.support[i]) ** 2).sum(1))
    torch.testing.assert_close(array.decision(x, chunk_rows=7), want, rtol=1e-12, atol=1e-12)


def test_shared_support_vectors_and_mixed_widths_give_the_plain_sum():
    """decision() evaluates each distinct (support vector, width) once; against the
    formula summed vector by vector, with vectors shared across SVMs and widths that differ."""
    g = torch.Generator().manual_seed(3)
    frames = torch.randn(40, 7, dtype=torch.float64, generator=g)
    n_svms = 6
    rows = torch.randint(0, 40, (90,), generator=g)  # frames repeat across (and within) SVMs
    owner = torch.randint(0, n_svms, (90,), generator=g).sort().values
    gamma = torch.tensor([0.1, 0.1, 0.5, 0.1, 0.02, 0.5], dtype=torch.float64)
    array = SVMArray(frames[rows], torch.randn(90, dtype=torch.float64, generator=g), owner,
                     torch.randn(n_svms, dtype=torch.float64, generator=g), gamma)
    x = torch.randn(13, 7, dtype=torch.float64, generator=g)
    want = array.intercept[None].repeat(13, 1)
    for i in range(90):
        j = int(owner[i])
        want[:, j] += array.dual[i] * torch.exp(-gamma[j] * ((x - array.support[i]) ** 2).sum(1))
    torch.testing.assert_close(array.decision(x, chunk_rows=5), want, rtol=1e-12, atol=1e-12)
