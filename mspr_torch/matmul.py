"""Large batched matrix products on the CPU, through the faster of two BLAS libraries.

Impostor search and validation in head training, and every distance matrix of
matching, are products of row-major embeddings with transposed ones (E = 64-128 deep,
thousands of rows and columns). PyTorch's CPU wheels multiply with Intel MKL; on the
2-core AMD EPYC this project is timed on, MKL runs a (20, 293, 96) . (20, 96, 2,861)
product of that form at 75-90 GFLOP/s, the OpenBLAS that NumPy ships with at
110-140 GFLOP/s (on contiguous operands the two are closer: 100-120 against 120-145).

:func:`bmm` and :func:`baddbmm` take the NumPy route for large CPU products that need
no gradient, when the backend says so (:func:`set_cpu_matmul`):

* ``"auto"`` (default): NumPy's BLAS where it is OpenBLAS (NumPy's own wheels), torch
  otherwise (a NumPy built on MKL would gain nothing). No timing decides: both
  libraries' rates swing by 1.5x from one second to the next on a shared machine, and a
  timed choice would change results (by float rounding) from run to run;
* ``"torch"``: always ``torch.bmm`` / ``torch.baddbmm``;
* ``"numpy"``: NumPy's BLAS wherever it applies.

NumPy's BLAS runs single-threaded inside, and the product is split by batch entry (or
rows) over ``torch.get_num_threads()`` Python threads: OpenBLAS's own thread pool keeps
spinning after a call and slows the torch operations that follow (a ``topk`` after
the product took twice its time). The two libraries round differently, so results
agree to float rounding, not to the last bit.
"""

from __future__ import annotations

import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

log = logging.getLogger(__name__)

BACKENDS = ("auto", "torch", "numpy")
#: Products below this many multiply-adds (about 10 ms of work) stay in torch. Below it,
#: handing the work to the Python threads, while torch's OpenMP workers still spin after
#: the previous operation, costs more than OpenBLAS gains: the matcher's chunks of 256
#: query rows (0.25 G multiply-adds each) took the 20 heads' equal-speed matching from
#: 0.66 to 0.93 s. The impostor search's and validation's chunks (1.6 G) and whole
#: distance matrices (3.4 G at 3,576 frames) are above it.
MIN_WORK = 1 << 30
_NUMPY_DTYPES = (torch.float32, torch.float64)

_backend = os.environ.get("MSPR_CPU_MATMUL", "auto")
_chosen: str | None = None  # what "auto" resolved to
_pool_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_pool_threads = 0
_limiter = None  # threadpoolctl controller of the BLAS libraries NumPy loaded


def set_cpu_matmul(backend: str) -> None:
    """Choose the library of large CPU products: ``auto`` | ``torch`` | ``numpy``."""
    global _backend, _chosen
    if backend not in BACKENDS:
        raise ValueError(f"cpu_matmul must be one of {list(BACKENDS)}, got {backend!r}")
    _backend, _chosen = backend, None


def cpu_matmul_backend() -> str:
    """The library large CPU products use now: ``torch`` or ``numpy``."""
    if _backend != "auto":
        return _backend
    global _chosen
    if _chosen is None:
        _chosen = "numpy" if numpy_blas_is_openblas() else "torch"
        log.info("CPU matrix products: %s (cpu_matmul=auto; torch|numpy fixes it)",
                 "NumPy's OpenBLAS" if _chosen == "numpy" else "torch")
    return _chosen


def numpy_blas_is_openblas() -> bool:
    """Whether NumPy was built on OpenBLAS (as its PyPI wheels are)."""
    try:
        blas = np.__config__.CONFIG["Build Dependencies"]["blas"]
    except (AttributeError, KeyError, TypeError):  # NumPy < 1.26 keeps no such record
        return False
    return "openblas" in str(blas.get("name", "")).lower() and bool(blas.get("found", True))


def bmm(a: torch.Tensor, b: torch.Tensor, *, out: torch.Tensor | None = None) -> torch.Tensor:
    """Batched product, like ``torch.bmm``.

    Args:
        a: (B, M, K).  b: (B, K, N), same dtype and device (any strides).
        out: optional (B, M, N) destination (a view with unit column stride is fine).

    Returns:
        (B, M, N) ``a @ b`` (``out`` when given).
    """
    if not _numpy_applies(a, b, out):
        return torch.bmm(a, b) if out is None else torch.bmm(a, b, out=out)
    if out is None:
        out = a.new_empty(a.shape[0], a.shape[1], b.shape[2])
    _numpy_bmm(a, b, out)
    return out


def baddbmm(
    input: torch.Tensor, a: torch.Tensor, b: torch.Tensor, *, alpha: float = 1.0,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``input + alpha * (a @ b)``, like ``torch.baddbmm`` (beta 1).

    Args:
        input: broadcastable to (B, M, N), e.g. (B, 1, N) column norms.
        a: (B, M, K).  b: (B, K, N).
        alpha: scale of the product.
        out: optional (B, M, N) destination (a view with unit column stride is fine).

    Returns:
        (B, M, N) tensor (``out`` when given).
    """
    if not _numpy_applies(a, b, out) or input.requires_grad:
        if out is None:
            return torch.baddbmm(input, a, b, alpha=alpha)
        return torch.baddbmm(input.expand(out.shape), a, b, alpha=alpha, out=out)
    if out is None:
        out = a.new_empty(a.shape[0], a.shape[1], b.shape[2])
    _numpy_bmm(a, b, out)
    return torch.add(input, out, alpha=alpha, out=out)


def _numpy_applies(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor | None) -> bool:
    if a.device.type != "cpu" or b.device.type != "cpu" or a.dtype not in _NUMPY_DTYPES:
        return False
    if a.dtype != b.dtype or a.ndim != 3 or b.ndim != 3 or a.shape[0] != b.shape[0]:
        return False  # torch raises its own error
    if a.shape[2] != b.shape[1]:
        return False
    if torch.is_grad_enabled() and (a.requires_grad or b.requires_grad):
        return False
    if out is not None and (out.dtype != a.dtype or out.device.type != "cpu" or out.ndim != 3
                            or out.stride(2) != 1 or out.stride(1) < out.shape[2]):
        return False  # BLAS writes row-major matrices (any row and batch strides)
    work = a.shape[0] * a.shape[1] * a.shape[2] * b.shape[2]
    return work >= MIN_WORK and cpu_matmul_backend() == "numpy"


def _blas_view(x: torch.Tensor) -> np.ndarray:
    """NumPy view of (B, M, K) whose matrices BLAS reads as they are (row- or column-major)."""
    _, s1, s2 = x.stride()
    _, m, k = x.shape
    if not ((s2 == 1 and s1 >= max(k, 1)) or (s1 == 1 and s2 >= max(m, 1))):
        x = x.contiguous()
    return x.detach().numpy()


def _numpy_bmm(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> None:
    an, bn, on = _blas_view(a), _blas_view(b), out.numpy()
    n_batch, m = an.shape[0], an.shape[1]
    threads = max(1, torch.get_num_threads())
    if n_batch >= threads:  # whole batch entries per thread
        edges = np.linspace(0, n_batch, threads + 1).round().astype(int)
        tasks = [(slice(e0, e1), slice(None)) for e0, e1 in zip(edges[:-1], edges[1:]) if e1 > e0]
    else:  # rows of each entry split over the threads
        per = -(-threads // n_batch)
        edges = np.linspace(0, m, per + 1).round().astype(int)
        tasks = [(i, slice(r0, r1)) for i in range(n_batch) for r0, r1 in zip(edges[:-1], edges[1:]) if r1 > r0]

    def run(task: tuple) -> None:
        bi, rows = task
        np.matmul(an[bi][..., rows, :], bn[bi], out=on[bi][..., rows, :])

    with _single_threaded_blas():
        if len(tasks) == 1:
            run(tasks[0])
        else:
            list(_thread_pool(threads).map(run, tasks))


def _thread_pool(threads: int) -> ThreadPoolExecutor:
    global _pool, _pool_threads
    with _pool_lock:
        if _pool is None or _pool_threads != threads:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(threads, thread_name_prefix="mspr-matmul")
            _pool_threads = threads
        return _pool


def _single_threaded_blas():
    global _limiter
    if _limiter is None:
        from threadpoolctl import ThreadpoolController  # noqa: PLC0415  (scans loaded libraries)

        _limiter = ThreadpoolController()
    return _limiter.limit(limits=1, user_api="blas")
