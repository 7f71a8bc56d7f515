"""PCA against a plain numpy SVD reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mspr_torch.features.pca import PCA


def data(n=120, d=30, seed=0) -> torch.Tensor:
    """Correlated data with a decaying spectrum and an offset mean."""
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.normal(size=(d, d)))[0]
    spectrum = 3.0 * 0.7 ** np.arange(d)
    x = rng.normal(size=(n, d)) * np.sqrt(spectrum) @ basis.T + rng.normal(size=d) * 5
    return torch.from_numpy(x)


def numpy_reference(x: np.ndarray):
    mean = x.mean(axis=0)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    return mean, vt, s**2 / (len(x) - 1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_matches_numpy_svd_up_to_sign(dtype):
    x = data()
    pca = PCA(n_components=7).fit(x.to(dtype))
    mean, vt, eig = numpy_reference(x.numpy())
    comps = pca.components.numpy()
    signs = np.sign((comps * vt[:7]).sum(axis=1))
    assert (np.abs(signs) == 1).all()
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    np.testing.assert_allclose(comps, vt[:7] * signs[:, None], atol=tol * 100)
    np.testing.assert_allclose(pca.mean.numpy(), mean, atol=tol * 10)
    np.testing.assert_allclose(pca.explained_variance.numpy(), eig[:7], rtol=tol * 10)
    y = pca(x.to(dtype))
    assert y.dtype == dtype and tuple(y.shape) == (120, 7) and pca.out_dim == 7 and pca.in_dim == 30
    ref = (x.numpy() - mean) @ vt[:7].T * signs
    np.testing.assert_allclose(y.double().numpy(), ref, atol=tol * 100)


def test_variance_fraction_keeps_fewest_components():
    x = data()
    _, _, eig = numpy_reference(x.numpy())
    cum = np.cumsum(eig) / eig.sum()
    for frac in (0.5, 0.9, 0.99):
        p = int(np.argmax(cum >= frac)) + 1
        pca = PCA(variance_fraction=frac).fit(x)
        assert pca.out_dim == p
        assert cum[p - 1] >= frac and (p == 1 or cum[p - 2] < frac)
        assert pca.explained_variance_ratio.sum().item() == pytest.approx(cum[p - 1])


def test_whitening_gives_unit_variance_and_guards_null_directions():
    x = data(n=200, d=12)
    y = PCA(n_components=5, whiten=True).fit(x)(x)
    np.testing.assert_allclose(y.var(dim=0, unbiased=True).numpy(), np.ones(5), rtol=1e-8)
    np.testing.assert_allclose((y.T @ y / 199).numpy(), np.eye(5), atol=1e-8)
    # rank-2 data in 6-D: the null directions are clamped, not divided by ~0
    rng = np.random.default_rng(1)
    low = torch.from_numpy(rng.normal(size=(50, 2)) @ rng.normal(size=(2, 6)))
    w = PCA(n_components=6, whiten=True).fit(low)
    assert torch.isfinite(w.scale).all()
    assert w.scale.max() / w.scale.min() <= (1 / w.eps) ** 0.5 * (1 + 1e-9)  # clamp at eps * max
    assert torch.isfinite(w(low)).all() and w(low)[:, 2:].abs().max() < 1e-2


def test_state_dict_round_trip_into_unfitted_pca(tmp_path):
    x = data()
    pca = PCA(variance_fraction=0.9, whiten=True).fit(x)
    torch.save(pca.state_dict(), tmp_path / "pca.pt")
    fresh = PCA(variance_fraction=0.9, whiten=True)
    assert not fresh.is_fitted
    fresh.load_state_dict(torch.load(tmp_path / "pca.pt", weights_only=True))
    assert fresh.out_dim == pca.out_dim and fresh.in_dim == 30
    torch.testing.assert_close(fresh(x), pca(x), rtol=0, atol=0)


def test_errors_name_the_sizes():
    pca = PCA(n_components=3)
    with pytest.raises(RuntimeError, match="not fitted"):
        pca(torch.zeros(2, 4))
    pca.fit(data(d=8))
    with pytest.raises(ValueError, match=r"D=8.*D=9"):
        pca(torch.zeros(5, 9))
    with pytest.raises(ValueError, match="n_components=50 exceeds"):
        PCA(n_components=50).fit(data(n=20, d=8))
    with pytest.raises(ValueError, match="variance_fraction"):
        PCA(variance_fraction=1.5)


def test_device_and_dtype_follow_input():
    pca = PCA(n_components=4).fit(data())
    y32 = pca(data().float())
    assert y32.dtype == torch.float32
    if torch.cuda.is_available():
        yc = pca.to("cuda")(data().float().cuda())
        assert yc.device.type == "cuda"
        torch.testing.assert_close(yc.cpu(), y32, rtol=1e-4, atol=1e-4)


def test_deterministic_sign():
    x = data()
    a = PCA(n_components=5).fit(x).components
    b = PCA(n_components=5).fit(x.flip(0)).components  # row order changes the SVD's signs
    torch.testing.assert_close(a, b, rtol=0, atol=1e-10)
    assert (a.gather(1, a.abs().argmax(1, keepdim=True)) > 0).all()
