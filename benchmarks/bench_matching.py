"""Benchmark of distances, sequence costs and per-scale argmins.

(1) all sequence costs and per-scale argmins (``SequenceMatcher`` forward: distances,
    Eq. 7 sums, best start and head per window) for 5 scales x 4 offset heads (sizes
    6..96) on an N x N route, against a plain loop (per head: ``cdist ** 2``, then one
    shifted-slice addition per window frame t, then ``argmin``). The plain loop runs
    on the same N x N route for one head per scale and is scaled by 4 (the 4 heads of
    a scale have identical shapes, hence identical work): no extrapolation in size.
(2) distance-matrix GFLOP/s (2 Q R E per head) of ``pairwise_sq_dist`` against a plain
    ``torch.mm`` of the same size, and against the ``baddbmm`` with broadcast norms it
    replaced.
(3) time and peak memory of the chunked recognition on a large route.
(4) speed search: the same 20 heads under 9 speed hypotheses (0.5-2x,
    the query resampled per hypothesis, every scale alike, as the pipeline does), and
    under the matcher's straight-line search over 9 slopes, beside equal speed. The
    default (shared distances) is timed ``--repeat`` rounds, each round timing equal speed
    and the speed search under both libraries' CPU products back to back.

Times are medians over ``--repeat`` runs; compare ratios within one run (shared
machines are noisy).

    python benchmarks/bench_matching.py [--quick] [--device cpu|cuda] [--dim 64 128] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import resource
import statistics
import time
from collections.abc import Callable

import torch

from mspr_torch import matmul
from mspr_torch.matching import (
    ScaleDistances,
    ScaleEmbeddings,
    SequenceMatcher,
    SpeedSearch,
    pairwise_sq_dist,
    query_steps,
)

SIZES = (6, 12, 24, 48, 96)


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _median_time(fn: Callable[[], object], dev: torch.device, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        _sync(dev)
        t0 = time.perf_counter()
        fn()
        _sync(dev)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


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


def plain_loop(scales: list[ScaleEmbeddings], heads: int | None = None) -> None:
    """Reference: per head, distances then a loop over t of shifted-slice additions."""
    for sc in scales:
        for h in range(sc.n_heads if heads is None else heads):
            d = torch.cdist(sc.query[h], sc.ref[h]) ** 2
            n_q, n_r = d.shape
            out = torch.zeros(n_q - sc.size + 1, n_r - sc.size + 1, dtype=d.dtype, device=d.device)
            for t in range(sc.size):
                out += d[t : t + n_q - sc.size + 1, t : t + n_r - sc.size + 1]
            out.argmin(1)


def double_loop(dist: torch.Tensor, length: int) -> torch.Tensor:
    """The definition itself: out[q, p] = sum_t dist[q + t, p + t], one (q, p) at a time."""
    n_q, n_r = dist.shape
    d = dist.tolist()
    out = [[0.0] * (n_r - length + 1) for _ in range(n_q - length + 1)]
    for q in range(n_q - length + 1):
        for p in range(n_r - length + 1):
            out[q][p] = sum(d[q + t][p + t] for t in range(length))
    return torch.tensor(out)


def bench_double_loop(n_small: int, n: int, dim: int, t_fast: float) -> None:
    """Time the literal double loop on a small route and scale it by Q'.R'.S to n x n, 20 heads."""
    g = torch.Generator().manual_seed(3)
    q, r = torch.randn(n_small, dim, generator=g), torch.randn(n_small, dim, generator=g)
    dist = pairwise_sq_dist(q, r)
    total = 0.0
    for size in (s for s in SIZES if s < n_small):
        t0 = time.perf_counter()
        double_loop(dist, size)
        elapsed = time.perf_counter() - t0
        work_small = (n_small - size + 1) ** 2 * size
        work_full = (n - size + 1) ** 2 * size
        total += 4 * elapsed * work_full / work_small
    print(f"(1b) literal Python double loop over (q, p, t) on {n_small} x {n_small}, scaled by "
          f"Q'.R'.S to {n} x {n} x 20 heads (distances excluded): {total:.0f} s -> "
          f"{total / t_fast:.0f}x slower than the batched matcher")


def run_all(scales: list[ScaleEmbeddings], matcher: SequenceMatcher) -> None:
    for sc in scales:
        matcher(sc)


def bench_recognition(n: int, dim: int, dev: torch.device, repeat: int) -> None:
    scales = bank(n, 20, dim, dev)
    run_all(bank(200, 20, dim, dev), SequenceMatcher())  # warm-up
    t_fast = _median_time(lambda: run_all(scales, SequenceMatcher()), dev, repeat)
    t_top5 = _median_time(lambda: run_all(scales, SequenceMatcher(top_k=5)), dev, repeat)
    per_head = _median_time(lambda: plain_loop(scales, heads=1), dev, max(1, repeat // 2))
    t_loop = 4 * per_head
    print(f"(1) E={dim}, 20 heads (5 scales x 4 offsets, sizes {SIZES}) on {n} x {n}: "
          f"{t_fast:.2f} s (top_k=1), {t_top5:.2f} s (top_k=5); plain loop {per_head:.2f} s "
          f"for one head per scale at the same size, x4 heads = {t_loop:.1f} s -> "
          f"{t_loop / t_fast:.1f}x faster")
    return t_fast


def bench_speed_search(n: int, dim: int, dev: torch.device, repeat: int) -> None:
    scales = bank(n, 20, dim, dev)
    speeds = SpeedSearch(count=9).speeds  # the 9 hypotheses of the speed target
    steps = {v: query_steps(n, v).frames.to(dev) for v in speeds if v != 1.0}

    def hypotheses() -> None:
        for v in speeds:
            for sc in scales:
                if v == 1.0:
                    SequenceMatcher()(sc)
                elif sc.size <= steps[v].numel():
                    SequenceMatcher()(ScaleEmbeddings(sc.size, sc.query[:, steps[v]], sc.ref))

    def shared() -> None:
        # the pipeline's default: each head's distances once, every hypothesis shows its rows
        for sc in scales:
            matcher = SequenceMatcher()
            dist = matcher.frame_distances(sc, sc.query)
            for v in speeds:
                at = None if v == 1.0 else steps[v]
                if at is None or sc.size <= at.numel():
                    matcher(ScaleDistances(sc.size, dist, at))

    lines = SequenceMatcher(speeds=list(speeds))
    # Equal speed and the speed search under each library's products, interleaved round by
    # round: this machine's speed drifts by tens of per cent within minutes, so timings
    # taken minutes apart do not compare (the ratio of each round is printed too).
    backend = matmul.cpu_matmul_backend()
    libraries = [backend]
    if dev.type == "cpu":
        libraries.append("torch" if backend == "numpy" else "numpy")
    rounds = {"equal": [], **{lib: [] for lib in libraries}}
    for _ in range(max(1, repeat)):
        rounds["equal"].append(_median_time(lambda: run_all(scales, SequenceMatcher()), dev, 1))
        for lib in libraries:
            matmul.set_cpu_matmul(lib)
            rounds[lib].append(_median_time(shared, dev, 1))
        matmul.set_cpu_matmul(backend)
    t_equal = statistics.median(rounds["equal"])
    t_shared = statistics.median(rounds[backend])
    ratios = [a / b for a, b in zip(rounds[backend], rounds["equal"])]
    print(f"(4) speed search, shared distances, {len(rounds['equal'])} interleaved rounds: "
          + ", ".join(f"{lib} products {' / '.join(f'{t:.2f}' for t in rounds[lib])} s"
                      for lib in libraries)
          + f"; equal speed {' / '.join(f'{t:.2f}' for t in rounds['equal'])} s; "
          f"{backend} against equal speed {' / '.join(f'{r:.1f}x' for r in ratios)} (cpu_matmul)")
    t_hyp = _median_time(hypotheses, dev, max(1, repeat // 2))
    t_line = _median_time(lambda: run_all(scales, lines), dev, max(1, repeat // 2))
    print(f"(4) speed search, E={dim}, 20 heads on {n} x {n}, {len(speeds)} speeds 0.5-2x: "
          f"{t_shared:.2f} s (median) with one distance matrix per head shared by the hypotheses (the "
          f"pipeline's default; {t_shared / t_equal:.1f}x equal speed's {t_equal:.2f} s), {t_hyp:.2f} s with "
          f"distances per hypothesis ({t_hyp / t_equal:.1f}x; the pipeline above "
          f"speed_search.shared_distances_gb), {t_line:.2f} s with straight-line search "
          f"(matching.speeds)")


def bench_distances(n: int, dim: int, dev: torch.device, repeat: int) -> None:
    g = torch.Generator().manual_seed(2)
    q = torch.randn(4, n, dim, generator=g).to(dev)
    r = torch.randn(4, n, dim, generator=g).to(dev)
    flops = 2.0 * q.shape[0] * n * n * dim

    def baddbmm() -> torch.Tensor:
        q_sq = (q * q).sum(-1, keepdim=True)
        r_sq = (r * r).sum(-1).unsqueeze(-2)
        return torch.baddbmm(q_sq + r_sq, q, r.transpose(1, 2), alpha=-2.0).clamp_min_(0)

    def mm() -> None:
        for h in range(q.shape[0]):
            torch.mm(q[h], r[h].T)

    pairwise_sq_dist(q, r)
    mm()
    t_d = _median_time(lambda: pairwise_sq_dist(q, r), dev, repeat)
    if dev.type == "cpu":
        backend = matmul.cpu_matmul_backend()
        for other in ("torch", "numpy"):
            matmul.set_cpu_matmul(other)
            pairwise_sq_dist(q, r)
            t_o = _median_time(lambda: pairwise_sq_dist(q, r), dev, repeat)
            print(f"(2) pairwise_sq_dist with CPU products by {other}: {flops / t_o / 1e9:.1f} GFLOP/s")
        matmul.set_cpu_matmul(backend)
    t_mm = _median_time(mm, dev, repeat)
    t_old = _median_time(baddbmm, dev, repeat)
    print(f"(2) distances 4 x {n} x {n} x E={dim}: {flops / t_d / 1e9:.1f} GFLOP/s "
          f"(pairwise_sq_dist) vs {flops / t_mm / 1e9:.1f} GFLOP/s (plain torch.mm) vs "
          f"{flops / t_old / 1e9:.1f} GFLOP/s (baddbmm with broadcast norms)")


def bench_memory(n: int, heads: int, dim: int, dev: torch.device) -> None:
    big = bank(n, heads, dim, torch.device("cpu"), seed=1)
    emb_bytes = sum(s.query.nbytes + s.ref.nbytes for s in big)
    big = [ScaleEmbeddings(s.size, s.query.to(dev), s.ref.to(dev)) for s in big]
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    _sync(dev)
    t0 = time.perf_counter()
    for s in big:
        SequenceMatcher()(s)
    _sync(dev)
    t_big = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    full = heads * n * n * 4 / 2**30
    msg = (f"(3) E={dim}, {n} x {n}, {heads} heads ({len(SIZES)} scales, chunk_rows=512): "
           f"{t_big:.1f} s; process peak RSS {after:.2f} GiB (was {before:.2f} GiB before; "
           f"embeddings {emb_bytes / 2**30:.2f} GiB); all heads' full float32 matrices would be "
           f"{full:.1f} GiB")
    if dev.type == "cuda":
        msg += f"; torch.cuda.max_memory_allocated {torch.cuda.max_memory_allocated(dev) / 2**30:.2f} GiB"
    print(msg)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes for CI")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dim", type=int, nargs="+", default=[64, 128], help="embedding dims E")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-memory", action="store_true", help="skip (3)")
    ap.add_argument("--cpu-matmul", default="auto", choices=matmul.BACKENDS,
                    help="library of large CPU products (mspr_torch.matmul)")
    args = ap.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    matmul.set_cpu_matmul(args.cpu_matmul)
    dev = torch.device(args.device)
    n_main, n_mem, mem_heads = (600, 2000, 24) if args.quick else (3576, 10000, 24)
    print("command: python " + " ".join(sys.argv))
    print(f"machine: {platform.processor() or platform.machine()}, cores={os.cpu_count()}, "
          f"torch threads={torch.get_num_threads()}, torch {torch.__version__}, device {dev}"
          + (f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else "")
          + (f", CPU products by {matmul.cpu_matmul_backend()}" if dev.type == "cpu" else ""))
    for dim in args.dim:
        t_fast = bench_recognition(n_main, dim, dev, args.repeat)
        bench_double_loop(120 if not args.quick else 60, n_main, dim, t_fast)
        bench_speed_search(n_main, dim, dev, args.repeat)
    for dim in args.dim:
        bench_distances(n_main, dim, dev, args.repeat)
    if not args.skip_memory:
        bench_memory(n_mem, mem_heads, args.dim[0], dev)


if __name__ == "__main__":
    main()
