"""Throughput of the Gist backbone (images/s), batched, at 48 x 64 by default.

    python benchmarks/bench_gist.py                 # 2048 images, batches of 256, 2 threads
    python benchmarks/bench_gist.py --quick         # CI smoke run (a few batches of 32)
    python benchmarks/bench_gist.py --device cuda --dtype float64

Times ``forward`` only (the frames are already resized, as after ``prepare``), after one
warm-up batch; reports the best and the median of the repeats (wall clock), and images per
CPU-second of this process, which is less sensitive to other load on a shared machine.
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
        rates, cpu_rates = [], []
        for _ in range(args.repeats):
            start, cpu_start = time.perf_counter(), time.process_time()
            for _ in range(n_batches):
                gist(images)
            sync()
            n = n_batches * args.batch_size
            rates.append(n / (time.perf_counter() - start))
            cpu_rates.append(n / max(time.process_time() - cpu_start, 1e-9))

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor()
    print(f"device: {device} ({name or platform.machine()}), dtype {args.dtype}")
    load = ", load average %.1f" % os.getloadavg()[0] if hasattr(os, "getloadavg") else ""
    threads = torch.get_num_threads()
    print(f"torch {torch.__version__}, threads {threads}, cores {os.cpu_count()}{load}")
    print(f"size {args.size[0]}x{args.size[1]}, batch {args.batch_size}, "
          f"{n_batches * args.batch_size} images x {args.repeats} repeats")
    print(f"images/s: best {max(rates):.0f}, median {statistics.median(rates):.0f}")
    # CPU seconds of this process (all threads): less sensitive to other load on the machine
    print(f"images per CPU-second: best {max(cpu_rates):.0f}")


if __name__ == "__main__":
    main()
