"""Feature backbones: throughput and GardensPoint day_left -> day_right R@1.

For every config in conf/features/*.yaml (plus EfficientNet-Lite0 with random
init as a baseline) this prints

- forward images/s on already decoded, resized tensors (batched);
- end-to-end images/s of ``extract_features`` on the JPEG files (decode +
  resize + forward, ``--workers`` decode threads);
- single-frame nearest-neighbour R@1 (+-2 frames) after PCA (90% variance) fitted
  on the reference traverse.

The convnet config names torchvision ImageNet weights; when they cannot be
obtained (offline) the row falls back to random init and says so.

Usage:
    python benchmarks/bench_features.py            # all 200 + 200 frames
    python benchmarks/bench_features.py --quick    # every 8th frame, 1 repeat, 1 thread
    python benchmarks/bench_features.py --device cuda
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import warnings

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mspr_torch.data import Route, list_images
from mspr_torch.features.base import to_tensor
from mspr_torch.features.extract import extract_features
from mspr_torch.features.pca import PCA
from mspr_torch.paths import PROJECT_ROOT, data_root

CONF_DIR = PROJECT_ROOT / "conf" / "features"
TOLERANCE_FRAMES = 2


def recall_at_1(ref: torch.Tensor, query: torch.Tensor, ref_idx: np.ndarray, query_idx: np.ndarray):
    pca = PCA(variance_fraction=0.9).fit(ref)
    best = torch.cdist(pca(query), pca(ref)).argmin(dim=1).numpy()  # [Q]
    ok = np.abs(ref_idx[best] - query_idx) <= TOLERANCE_FRAMES
    return float(ok.mean()), pca.out_dim


def build_backbones() -> list[tuple[str, object, int]]:
    rows = []
    for path in sorted(CONF_DIR.glob("*.yaml")):
        cfg = OmegaConf.load(path)
        name = cfg.name
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                bb = instantiate(cfg.backbone)
        except ImportError as err:
            print(f"skip {name}: {err}", file=sys.stderr)
            continue
        except Exception as err:  # e.g. torchvision weights not downloadable
            if "weights" not in cfg.backbone:
                raise
            cause = err.__cause__ or err  # hydra wraps the builder's error
            print(f"{name}: {str(cause)[:160]}... -> random init", file=sys.stderr)
            cfg.backbone.weights = None
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                bb = instantiate(cfg.backbone)
            name += " (random init)"
        rows.append((name, bb, int(cfg.batch_size)))
        if "EfficientNetLite" in cfg.backbone._target_:
            cfg.backbone.pretrained = False
            rows.append((name + " (random init)", instantiate(cfg.backbone), int(cfg.batch_size)))
    return rows


def time_forward(bb, frames: list[np.ndarray], batch_size: int, device: torch.device, repeats: int):
    x = to_tensor(np.stack([bb.prepare(f) for f in frames]))  # [N,3,H,W]
    bb.to(device).eval()
    with torch.inference_mode():
        bb(x[:batch_size].to(device))  # warm-up
        best = float("inf")
        for _ in range(repeats):
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            for s in range(0, len(x), batch_size):
                bb(x[s : s + batch_size].to(device))
            if device.type == "cuda":
                torch.cuda.synchronize()
            best = min(best, time.perf_counter() - t0)
    return len(x) / best


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="every 8th frame, one timing repeat")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workers", type=int, default=2, help="decode threads for end to end")
    ap.add_argument("--only", nargs="*", help="backbone names to run (default: all)")
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads (default: torch's, 1 with --quick); 1 suits a busy CPU",
    )
    args = ap.parse_args(argv)
    if args.threads is None and args.quick:
        args.threads = 1  # CI smoke run: shared runners make multi-threaded convs spin
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    root = data_root() / "gardens_point_walking" / "GardensPointWalking"
    if not root.is_dir():
        sys.exit(f"GardensPoint not found at {root} (set MSPR_DATA_DIR)")
    step = 8 if args.quick else 1
    repeats = 1 if args.quick else 3
    ref_files = list_images(root / "day_left")[::step]
    query_files = list_images(root / "day_right")[::step]
    idx = np.arange(0, 200, step)[: len(ref_files)]
    ref, query = Route("day_left", frames=ref_files), Route("day_right", frames=query_files)
    n_time = min(16 if args.quick else 64, len(ref_files))
    decoded = [ref.image(i) for i in range(n_time)]

    dev_name = (
        torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else platform.processor() or "cpu"
    )
    print("# command: python " + " ".join(sys.argv))
    print(
        f"# machine: {os.cpu_count()} cores, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"device {device} [{dev_name}], python {platform.python_version()}"
    )
    print(
        f"# GardensPoint day_left -> day_right, {len(ref_files)} + {len(query_files)} frames"
        f"{' (quick: every 8th)' if args.quick else ''}, R@1 within +-{TOLERANCE_FRAMES} frames, "
        f"PCA 90% fitted on day_left; end to end with {args.workers} decode threads"
    )
    header = f"{'backbone':34s} {'input':>9s} {'D':>5s} {'P':>4s} {'fwd img/s':>10s} {'e2e img/s':>10s} {'R@1':>6s}"
    print(header)
    print("-" * len(header))
    for name, bb, batch_size in build_backbones():
        if args.only and name.split(" ")[0] not in args.only:
            continue
        fwd = time_forward(bb, decoded, batch_size, device, repeats)
        kw = {
            "batch_size": batch_size,
            "device": device,
            "num_workers": args.workers,
            "progress": False,
        }
        t0 = time.perf_counter()
        f_ref = extract_features(ref, bb, **kw)
        e2e = len(ref) / (time.perf_counter() - t0)
        f_query = extract_features(query, bb, **kw)
        r1, p = recall_at_1(f_ref, f_query, idx, idx)
        size = "x".join(str(v) for v in bb.input_size)
        print(
            f"{name:34s} {size:>9s} {bb.out_dim:5d} {p:4d} {fwd:10.1f} {e2e:10.1f} {r1:6.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
