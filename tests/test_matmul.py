"""Large CPU products through NumPy's BLAS against torch's, and the backend switch."""

from __future__ import annotations

import pytest
import torch

from mspr_torch import matmul


@pytest.fixture
def numpy_backend(monkeypatch):
    """Every product through NumPy's BLAS, however small; the setting restored after."""
    monkeypatch.setattr(matmul, "MIN_WORK", 0)
    before = matmul._backend
    matmul.set_cpu_matmul("numpy")
    yield
    matmul.set_cpu_matmul(before)


def _operands(dtype: torch.dtype, batch: int = 3, m: int = 37, k: int = 11, n: int = 29):
    g = torch.Generator().manual_seed(0)
    a = torch.randn(batch, m, k, generator=g, dtype=dtype)
    b_rows = torch.randn(batch, n, k, generator=g, dtype=dtype)
    return a, b_rows


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("batch", [1, 2, 5])
def test_bmm_equals_torch_for_every_layout(numpy_backend, dtype, threads, batch):
    a, b_rows = _operands(dtype, batch=batch)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)  # batch < threads splits rows, batch >= threads entries
    try:
        tol = dict(rtol=1e-5, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-12)
        for b in (b_rows.transpose(1, 2), b_rows.transpose(1, 2).contiguous()):  # column- and row-major
            want = torch.bmm(a, b)
            torch.testing.assert_close(matmul.bmm(a, b), want, **tol)
            # a view with a longer row stride, as the matcher's chunk buffers are
            wide = torch.full((batch, a.shape[1], b.shape[2] + 7), float("nan"), dtype=dtype)
            got = matmul.bmm(a, b, out=wide[:, :, : b.shape[2]])
            torch.testing.assert_close(got, want, **tol)
            assert got.data_ptr() == wide.data_ptr()
            assert torch.isnan(wide[:, :, b.shape[2]:]).all()  # nothing written past the view
            # a (B, M, K) operand with strides BLAS cannot read is copied first
            a_odd = torch.randn(batch, a.shape[2], a.shape[1] * 2, dtype=dtype)[:, :, ::2].transpose(1, 2)
            torch.testing.assert_close(matmul.bmm(a_odd, b), torch.bmm(a_odd, b), **tol)
    finally:
        torch.set_num_threads(before)


def test_baddbmm_equals_torch(numpy_backend):
    a, b_rows = _operands(torch.float32)
    b = b_rows.transpose(1, 2)
    norms = (b_rows * b_rows).sum(-1).unsqueeze(1)  # (B, 1, N) broadcast over rows
    want = torch.baddbmm(norms, a, b, alpha=-2.0)
    torch.testing.assert_close(matmul.baddbmm(norms, a, b, alpha=-2.0), want, rtol=1e-5, atol=1e-5)
    out = torch.empty_like(want)
    assert matmul.baddbmm(norms, a, b, alpha=-2.0, out=out) is out
    torch.testing.assert_close(out, want, rtol=1e-5, atol=1e-5)


def test_products_that_need_a_gradient_stay_in_torch(numpy_backend):
    a, b_rows = _operands(torch.float32)
    a.requires_grad_(True)
    b = b_rows.transpose(1, 2)
    matmul.bmm(a, b).sum().backward()
    torch.testing.assert_close(a.grad, b.sum(2).unsqueeze(1).expand_as(a))


def test_torch_backend_is_torch_bit_for_bit(monkeypatch):
    monkeypatch.setattr(matmul, "MIN_WORK", 0)
    before = matmul._backend
    matmul.set_cpu_matmul("torch")
    try:
        a, b_rows = _operands(torch.float32)
        b = b_rows.transpose(1, 2)
        assert torch.equal(matmul.bmm(a, b), torch.bmm(a, b))
        norms = b_rows.sum(-1).unsqueeze(1)
        assert torch.equal(matmul.baddbmm(norms, a, b, alpha=-2.0), torch.baddbmm(norms, a, b, alpha=-2.0))
    finally:
        matmul.set_cpu_matmul(before)


def test_auto_takes_numpy_where_it_is_openblas(monkeypatch):
    before = matmul._backend
    try:
        for openblas, want in ((True, "numpy"), (False, "torch")):
            monkeypatch.setattr(matmul, "numpy_blas_is_openblas", lambda v=openblas: v)
            matmul.set_cpu_matmul("auto")
            assert matmul.cpu_matmul_backend() == want
    finally:
        matmul.set_cpu_matmul(before)


def test_this_numpy_reports_its_blas():
    import numpy as np

    name = str(np.__config__.CONFIG["Build Dependencies"]["blas"]["name"]).lower()
    assert matmul.numpy_blas_is_openblas() == ("openblas" in name)


def test_unknown_backend_is_refused_by_name():
    with pytest.raises(ValueError, match=r"cpu_matmul must be one of .*'mkl'"):
        matmul.set_cpu_matmul("mkl")


def test_auto_backend_multiplies_like_torch(monkeypatch):
    monkeypatch.setattr(matmul, "MIN_WORK", 0)
    before = matmul._backend
    matmul.set_cpu_matmul("auto")
    try:
        a = torch.randn(2, 512, 96)
        b = torch.randn(2, 96, 512)
        torch.testing.assert_close(matmul.bmm(a, b), torch.bmm(a, b), rtol=1e-5, atol=1e-4)
        assert matmul._chosen in ("torch", "numpy")
    finally:
        matmul.set_cpu_matmul(before)


def test_small_products_stay_in_torch_bit_for_bit():
    before = matmul._backend
    matmul.set_cpu_matmul("numpy")
    try:
        a = torch.randn(4, 64, 66)
        b = torch.randn(4, 66, 300)
        assert torch.equal(matmul.bmm(a, b), torch.bmm(a, b))  # 5 M multiply-adds < MIN_WORK
    finally:
        matmul.set_cpu_matmul(before)

