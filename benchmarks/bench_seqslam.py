"""SeqSLAM speed (difference matrix, trajectory search on a large random matrix, against plain code) and accuracy.

Difference matrix: ``sad_difference_matrix`` on ``size`` x 2,048 vectors of
OpenSeqSLAM's 17 integer levels (the integer-code path) against ``torch.cdist(p=1)``
on the same vectors, both on ``--device``.

Speed: contrast enhancement and trajectory search (OpenSeqSLAM defaults: ds = 10,
velocities 0.8..1.2 step 0.1, top-5) on a random ``size x size`` difference matrix
(3,576 frames by default, the length of the Eynsham traverses). The plain loop of
``tests/baselines/seqslam_loops.py`` (nested loops over query frames, starts,
velocities and steps, as OpenSeqSLAM's MATLAB) is timed on a small matrix and
scaled up by ((Q_big - ds) R_big) / ((Q_small - ds) R_small): its work is linear
in the number of (answered query frame, start) pairs. On the small matrix more
trajectories leave the route early (the loop stops at the first step past the
end), so the scaled figure slightly underestimates the loop.

Accuracy: GardensPoint walking, day_left -> day_right and day_right -> night_right,
recall@1 and recall at 100 % precision with a +-2-frame tolerance.

    python benchmarks/bench_seqslam.py            # full
    python benchmarks/bench_seqslam.py --quick    # CI: small sizes, one route pair
    python benchmarks/bench_seqslam.py --device cuda
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "baselines"))

from mspr_torch.baselines import (  # noqa: E402
    SeqSLAM,
    enhance_contrast,
    make_velocities,
    sad_difference_matrix,
    trajectory_search,
)
from mspr_torch.data import Route, frame_tolerance_mask, list_images  # noqa: E402
from mspr_torch.eval.metrics import evaluate_match  # noqa: E402
from mspr_torch.paths import data_root  # noqa: E402
from seqslam_loops import search_loop  # noqa: E402

PAIRS = [("day_left", "day_right"), ("day_right", "night_right")]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn, device: torch.device, repeats: int) -> tuple[float, object]:
    fn()  # warm-up
    _sync(device)
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench_difference(size: int, device: torch.device, repeats: int) -> None:
    g = torch.Generator().manual_seed(0)
    levels = lambda n: (127 + (torch.randn(n, 2048, generator=g) * 3).round().clamp(-8, 8))  # noqa: E731
    query, ref = levels(size - 8).to(device), levels(size).to(device)
    t_fast, fast = _timed(lambda: sad_difference_matrix(query, ref), device, repeats)
    t_cdist, plain = _timed(lambda: torch.cdist(query, ref, p=1.0) / 2048, device, 1)
    same = bool(torch.equal(fast, plain))
    print(f"difference matrix {size - 8} x {size}, 2,048 pixels of 17 levels, on {device}:")
    print(f"  sad_difference_matrix {t_fast:8.3f} s   (best of {repeats})")
    print(f"  torch.cdist(p=1)      {t_cdist:8.3f} s   -> {t_cdist / t_fast:.1f}x, "
          f"identical: {same}")


def bench_speed(size: int, loop_size: int, device: torch.device, repeats: int) -> None:
    g = torch.Generator().manual_seed(0)
    diff = (torch.rand(size, size, generator=g) * 100).to(device)
    velocities = make_velocities()
    t_enh, dd = _timed(lambda: enhance_contrast(diff, 10), device, repeats)
    t_search, _ = _timed(
        lambda: trajectory_search(dd, 10, velocities, "centered", top_k=5), device, repeats
    )
    print(f"batched  {size} x {size} float32 on {device}:")
    print(f"  enhance_contrast   {t_enh:8.3f} s")
    print(f"  trajectory_search  {t_search:8.3f} s   (best of {repeats})")

    small = torch.rand(loop_size, loop_size, generator=g, dtype=torch.float64).numpy()
    t0 = time.perf_counter()
    search_loop(small, 10, [8, 9, 10, 11, 12], 10, "centered", 10, 5)
    t_loop = time.perf_counter() - t0
    # Work is one (start, velocity, step) loop per answered query frame and start.
    scale = ((size - 10) * size) / ((loop_size - 10) * loop_size)
    t_loop_big = t_loop * scale
    print(f"plain loop {loop_size} x {loop_size}: {t_loop:.3f} s -> scaled by "
          f"({size}-10)*{size} / (({loop_size}-10)*{loop_size}) = {scale:,.0f}x: ~{t_loop_big:,.0f} s "
          f"({t_loop_big / 3600:.1f} h); speed-up of the batched search ~{t_loop_big / t_search:,.0f}x")


def bench_accuracy(pairs: list[tuple[str, str]], device: torch.device) -> None:
    folder = data_root() / "gardens_point_walking" / "GardensPointWalking"
    if not folder.is_dir():
        print(f"GardensPoint not found at {folder}; accuracy skipped (set MSPR_DATA_DIR)")
        return
    seq = SeqSLAM()
    feats = {}
    for name in {n for pair in pairs for n in pair}:
        feats[name] = seq.preprocess(Route(name, frames=list_images(folder / name))).to(device)
    print(f"GardensPoint, +-2 frames, {seq!r}:")
    for ref_name, query_name in pairs:
        t0 = time.perf_counter()
        m = seq.match_features(feats[query_name], feats[ref_name]).cpu()
        dt = time.perf_counter() - t0
        gt = frame_tolerance_mask(len(m.index), feats[ref_name].shape[0], 2)
        metrics = evaluate_match(m, gt)
        print(f"  {ref_name:>10} -> {query_name:<12} R@1 = {metrics.recall_at_1:.3f}  "
              f"R@100P = {metrics.recall_at_100p:.3f}  ({metrics.n_answered} answered, "
              f"match {dt:.2f} s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes for CI")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--size", type=int, default=None, help="frames per route (default 3576)")
    parser.add_argument("--loop-size", type=int, default=None, help="plain-loop matrix side")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--no-accuracy", action="store_true", help="skip GardensPoint")
    args = parser.parse_args()
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    size = args.size or (400 if args.quick else 3576)
    loop_size = args.loop_size or (40 if args.quick else 100)
    repeats = 1 if args.quick else 3

    print("command: python " + " ".join(sys.argv))
    print(f"python {platform.python_version()}, torch {torch.__version__}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{torch.get_num_threads()} torch threads, device {device}"
          + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""))
    bench_difference(size, device, repeats)
    bench_speed(size, loop_size, device, repeats)
    if not args.no_accuracy:
        bench_accuracy(PAIRS[:1] if args.quick else PAIRS, device)


if __name__ == "__main__":
    main()
