"""Spearman nearest neighbour against a plain scipy.stats.spearmanr loop, and as a method."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from scipy.stats import rankdata, spearmanr

from mspr_torch.methods import SpearmanNearestNeighbour
from mspr_torch.methods.spearman import average_ranks, spearman_nearest_neighbour
from tests.helpers import compose_config


def plain_spearman(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(Q, R) 1 - rho by scipy, one pair at a time."""
    out = np.empty((len(query), len(ref)))
    for i, q in enumerate(query):
        for j, r in enumerate(ref):
            out[i, j] = 1.0 - spearmanr(q, r).statistic
    return out


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("ties", [False, True])
def test_matches_scipy_loop(dtype, ties):
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(13, 20))
    query = ref[rng.integers(0, 13, 9)] + 0.8 * rng.normal(size=(9, 20))
    if ties:  # coarse values: many ties, ranked by their average as scipy does
        ref, query = np.round(ref), np.round(query)
    dist = plain_spearman(query, ref)
    match = spearman_nearest_neighbour(torch.from_numpy(query).to(dtype), torch.from_numpy(ref).to(dtype),
                                       k=4, chunk_size=4)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    order = np.argsort(dist, axis=1, kind="stable")
    np.testing.assert_allclose(match.cost.double().numpy(), dist.min(axis=1), atol=tol)
    # the answer is the most correlated frame (any of them when several tie exactly)
    best = dist[np.arange(9), match.index.numpy()]
    np.testing.assert_allclose(best, dist.min(axis=1), atol=tol)
    np.testing.assert_allclose(dist[np.arange(9)[:, None], match.ranked.numpy()],
                               np.take_along_axis(dist, order[:, :4], 1), atol=tol)
    assert match.cost.dtype == dtype and match.ranked.shape == (9, 4)


def test_average_ranks_equal_rankdata():
    x = torch.tensor([[3.0, 1.0, 3.0, 2.0, 3.0], [0.5, 0.5, 0.5, 0.5, -1.0]])
    np.testing.assert_array_equal(average_ranks(x).numpy(), rankdata(x.numpy(), axis=1))


def test_rank_rule_ignores_monotonic_changes_and_flags_constant_frames():
    rng = np.random.default_rng(1)
    ref = torch.from_numpy(rng.normal(size=(10, 16)))
    query = ref[[4, 7, 1]] + 0.01 * torch.from_numpy(rng.normal(size=(3, 16)))
    plain = spearman_nearest_neighbour(query, ref)
    warped = spearman_nearest_neighbour(torch.exp(3 * query) + 5, ref)  # same order per frame
    assert plain.index.tolist() == [4, 7, 1] and torch.equal(plain.index, warped.index)
    torch.testing.assert_close(plain.cost, warped.cost)
    const = spearman_nearest_neighbour(torch.ones(1, 16, dtype=torch.float64), ref, k=12)
    assert float(const.cost[0]) == pytest.approx(1.0)  # no ranking: rho taken as 0
    assert const.ranked[0, 10:].tolist() == [-1, -1]  # R = 10 < k padded


def test_bad_input_names_the_shapes():
    with pytest.raises(ValueError, match=r"\(3, 4\) and \(5, 6\)"):
        spearman_nearest_neighbour(torch.zeros(3, 4), torch.zeros(5, 6))
    with pytest.raises(ValueError, match="E >= 2"):
        spearman_nearest_neighbour(torch.zeros(3, 1), torch.zeros(5, 1))
    with pytest.raises(ValueError, match="k must be >= 1"):
        spearman_nearest_neighbour(torch.zeros(3, 4), torch.zeros(5, 4), k=0)


def test_method_entry_runs_on_the_shared_inputs(tmp_path):
    from mspr_torch.data.synthetic import load_synthetic
    from mspr_torch.heads import HeadBank
    from mspr_torch.matching import SequenceMatcher
    from mspr_torch.methods import build_inputs
    from mspr_torch.scales import Scale

    cfg = compose_config("train", [], tmp_path)
    names = list(cfg.methods)
    assert names.index("nearest_neighbour_spearman") == names.index("nearest_neighbour_learned") + 1
    method = instantiate(cfg.methods.nearest_neighbour_spearman)
    assert isinstance(method, SpearmanNearestNeighbour) and method.k == 5
    pair = load_synthetic(n_frames=60, image_size=(32, 48), seed=3)
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(len(pair.reference), 8, generator=g)
    qry = torch.randn(len(pair.query), 8, generator=g)
    bank = HeadBank([Scale(size=4, offsets=2)], in_dim=8)
    inputs = build_inputs(pair, ref, qry, bank, SequenceMatcher(top_k=5), torch.device("cpu"))
    (result,) = method.run("nearest_neighbour_spearman", inputs).results
    direct = spearman_nearest_neighbour(inputs.query, inputs.reference)  # the centred features
    assert result.name == "nearest_neighbour_spearman"
    assert torch.equal(result.match.index, direct.index) and torch.equal(result.match.cost, direct.cost)
