"""Throughput of the Gist backbone (images/s), batched, at 48 x 64 by default.

    python benchmarks/bench_gist.py                 # 2048 images, batches of 256, 2 threads
    python benchmarks/bench_gist.py --quick         # CI smoke run (a few batches of 32)
    python benchmarks/bench_gist.py --device cuda --dtype float64

Times ``forward`` only (the frames are already resized, as after ``prepare``), after one
warm-up batch; reports the best and the median of the repeats.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from mspr_torch.features.gist import Gist


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=2048, help="images per repeat")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--size", type=int, nargs=2, default=(48, 64), metavar=("H", "W"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--quick", action="store_true", help="small run for CI")
    args = parser.parse_args()
    if args.quick:
        args.images, args.batch_size, args.repeats = 64, 32, 1

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    gist = Gist(image_size=tuple(args.size)).to(device)
    images = torch.rand(args.batch_size, 3, *args.size, dtype=dtype, device=device)
    n_batches = max(1, args.images // args.batch_size)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    with torch.inference_mode():
        gist(images)  # warm-up: FFT plans, allocator
        sync()
        rates = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            for _ in range(n_batches):
                gist(images)
            sync()
            rates.append(n_batches * args.batch_size / (time.perf_counter() - start))

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor()
    print(f"device: {device} ({name or platform.machine()}), dtype {args.dtype}")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, cores {os.cpu_count()}")
    print(f"size {args.size[0]}x{args.size[1]}, batch {args.batch_size}, "
          f"{n_batches * args.batch_size} images x {args.repeats} repeats")
    print(f"images/s: best {max(rates):.0f}, median {statistics.median(rates):.0f}")


if __name__ == "__main__":
    main()
