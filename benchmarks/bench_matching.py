"""Benchmark of distances, sequence costs and per-scale argmins.

(1) all sequence costs and per-scale argmins for 5 scales x 4 offsets (sizes 6..96)
    on an N x N route, against a plain loop over (t) timed on a smaller route and
    scaled by Q * R * length; (2) distance-matrix GFLOP/s against a plain torch.mm of
    the same size; (3) peak memory of the chunked recognition on a large route.

    python benchmarks/bench_matching.py [--quick] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time

import torch

from mspr_torch.matching import ScaleEmbeddings, SequenceMatcher, pairwise_sq_dist

SIZES = (6, 12, 24, 48, 96)


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def bank(n: int, heads: int, dim: int, dev: torch.device, seed: int = 0) -> list[ScaleEmbeddings]:
    g = torch.Generator().manual_seed(seed)
    ref = torch.randn(heads, n, dim, generator=g)
    query = ref + 0.5 * torch.randn(heads, n, dim, generator=g)
    counts = [heads // len(SIZES) + (i < heads % len(SIZES)) for i in range(len(SIZES))]
    edges = [sum(counts[:i]) for i in range(len(SIZES) + 1)]
    return [
        ScaleEmbeddings(s, query[edges[i] : edges[i + 1]].to(dev), ref[edges[i] : edges[i + 1]].to(dev))
        for i, s in enumerate(SIZES)
    ]


def plain_loop(scales: list[ScaleEmbeddings]) -> None:
    """Reference: per head, distances then a loop over t of shifted-slice additions."""
    for sc in scales:
        for h in range(sc.n_heads):
            d = torch.cdist(sc.query[h], sc.ref[h]) ** 2
            n_q, n_r = d.shape
            out = torch.zeros(n_q - sc.size + 1, n_r - sc.size + 1, dtype=d.dtype, device=d.device)
            for t in range(sc.size):
                out += d[t : t + n_q - sc.size + 1, t : t + n_r - sc.size + 1]
            out.argmin(1)


def run_all(scales: list[ScaleEmbeddings], matcher: SequenceMatcher) -> None:
    for sc in scales:
        matcher(sc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes for CI")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dim", type=int, default=64, help="embedding dim E")
    args = ap.parse_args()
    dev = torch.device(args.device)
    n_main, n_loop, n_mem, mem_heads = (600, 300, 2000, 24) if args.quick else (3576, 600, 10000, 24)
    print(f"machine: {platform.processor() or platform.machine()}, cores={os.cpu_count()}, "
          f"torch threads={torch.get_num_threads()}, torch {torch.__version__}, device {dev}"
          + (f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else ""))
    matcher = SequenceMatcher()

    # (1) all sequence costs + per-scale argmins, 20 heads.
    scales = bank(n_main, 20, args.dim, dev)
    run_all(bank(200, 20, args.dim, dev), matcher)  # warm-up
    _sync(dev)
    t0 = time.perf_counter()
    run_all(scales, matcher)
    _sync(dev)
    t_fast = time.perf_counter() - t0
    small = bank(n_loop, 20, args.dim, dev)
    _sync(dev)
    t0 = time.perf_counter()
    plain_loop(small)
    _sync(dev)
    t_loop_small = time.perf_counter() - t0
    work = lambda n: sum(4 * (n - s + 1) ** 2 * s for s in SIZES)  # noqa: E731  Q*R*length
    t_loop = t_loop_small * work(n_main) / work(n_loop)
    print(f"(1) 20 heads (5 scales x 4 offsets, sizes {SIZES}) on {n_main} x {n_main}: "
          f"{t_fast:.2f} s; plain loop {t_loop_small:.2f} s on {n_loop} x {n_loop}, scaled by "
          f"Q*R*length to {t_loop:.1f} s -> {t_loop / t_fast:.0f}x faster")

    # (2) distance matrices vs torch.mm.
    q, r = scales[-1].query, scales[-1].ref  # [4, N, E]
    flops = 2.0 * q.shape[0] * q.shape[1] * r.shape[1] * q.shape[2]
    reps = 3
    pairwise_sq_dist(q, r)
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(reps):
        pairwise_sq_dist(q, r)
    _sync(dev)
    t_d = (time.perf_counter() - t0) / reps
    torch.bmm(q, r.transpose(1, 2))
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(reps):
        for h in range(q.shape[0]):
            torch.mm(q[h], r[h].T)
    _sync(dev)
    t_mm = (time.perf_counter() - t0) / reps
    print(f"(2) distances 4 x {n_main} x {n_main} x E={args.dim}: {flops / t_d / 1e9:.1f} GFLOP/s "
          f"(pairwise_sq_dist) vs {flops / t_mm / 1e9:.1f} GFLOP/s (plain torch.mm)")

    # (3) peak memory on a large route, 24 heads.
    del scales, small
    big = bank(n_mem, mem_heads, args.dim, torch.device("cpu"), seed=1)
    emb_bytes = sum(s.query.nbytes + s.ref.nbytes for s in big)
    big = [ScaleEmbeddings(s.size, s.query.to(dev), s.ref.to(dev)) for s in big]
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    t0 = time.perf_counter()
    for s in big:
        SequenceMatcher(chunk_rows=256)(s)
    _sync(dev)
    t_big = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    full = mem_heads * n_mem * n_mem * 4 / 2**30
    msg = (f"(3) {n_mem} x {n_mem}, {mem_heads} heads ({len(SIZES)} scales, chunk_rows=256): "
           f"{t_big:.1f} s; process peak RSS {after:.2f} GiB (was {before:.2f} GiB before; "
           f"embeddings {emb_bytes / 2**30:.2f} GiB); all heads' full float32 matrices would be "
           f"{full:.1f} GiB")
    if dev.type == "cuda":
        msg += f"; torch.cuda.max_memory_allocated {torch.cuda.max_memory_allocated(dev) / 2**30:.2f} GiB"
    print(msg)


if __name__ == "__main__":
    main()
