"""Benchmark: train and score the SVM arrays of three scales, against the LMNN heads.

Both train on the same features: 3,576 reference frames x 96-d shaped like a traverse
(a smooth random walk plus per-frame noise, as in bench_heads.py); the query is the
reference with fresh noise (``--query-noise`` x each dimension's spread).

    python benchmarks/bench_svm.py                  # conf/svm/default.yaml vs heads=lmnn
    python benchmarks/bench_svm.py --svm paper      # every other segment as negatives
    python benchmarks/bench_svm.py --n-jobs 2       # SVMs of an array in 2 processes
    python benchmarks/bench_svm.py --quick          # CI: 960 frames x 64-d
    python benchmarks/bench_svm.py --device cuda    # scoring (decision function) on CUDA

Prints per scale the SVM count, support vectors, chosen C and gamma, training time
(cross-validation included) and scoring time (the torch decision function of every SVM
on every query frame, then Eq. 2-5), the held-out segment accuracy of the chosen point,
and the LMNN heads' training time to early stop in the same process.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import tempfile
import time
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_heads import walk_features  # noqa: E402

from mspr_torch.scales import build_tilings, make_scales  # noqa: E402
from mspr_torch.svm import cut_segments, frame_scores, query_windows, recognise, train_array  # noqa: E402
from mspr_torch.training import train_heads  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="960 frames x 64-d (CI)")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--dim", type=int, default=None)
    ap.add_argument("--svm", default="default", help="conf/svm/<name>.yaml: default | paper")
    ap.add_argument("--n-jobs", type=int, default=None, help="joblib workers per array (default: the config's)")
    ap.add_argument("--device", default="cpu", help="where the decision function runs: cpu | cuda")
    ap.add_argument("--query-noise", type=float, default=0.3,
                    help="query = reference + this x per-dimension std x Gaussian noise")
    ap.add_argument("--heads", default="lmnn", help="conf/heads/<name>.yaml to time; 'skip' to leave out")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    n = args.frames or (960 if args.quick else 3576)
    p = args.dim or (64 if args.quick else 96)
    device = torch.device(args.device)
    x = walk_features(n, p)
    x = x / (x[1:] - x[:-1]).pow(2).sum(1).mean().sqrt()  # mean adjacent-frame sq. distance = 1
    g = torch.Generator().manual_seed(7)
    query = x + args.query_noise * x.std(0) * torch.randn(x.shape, generator=g)
    x, query = x - x.mean(0), query - query.mean(0)

    node = OmegaConf.load(ROOT / "conf" / "svm" / "default.yaml")
    if args.svm != "default":
        node = OmegaConf.merge(node, OmegaConf.load(ROOT / "conf" / "svm" / f"{args.svm}.yaml"))
        node.pop("defaults", None)
    settings = instantiate(node)
    if args.n_jobs is not None:
        settings = dataclasses.replace(settings, n_jobs=args.n_jobs)
    print("command: python " + " ".join(sys.argv))
    print(f"problem: {n} reference and query frames x {p}-d; svm={args.svm}: scales {list(settings.scales)} "
          f"{settings.unit}, negatives {settings.negatives} (N={settings.n_adjacent}), grid "
          f"{len(settings.grid)} points x {settings.cv_folds} folds, n_jobs {settings.n_jobs}")

    segments, arrays, train_s = [], [], []
    for size in settings.scales:
        seg = cut_segments(n, int(size))
        t = time.perf_counter()
        arrays.append(train_array(x, seg, settings))
        train_s.append(time.perf_counter() - t)
        segments.append(seg)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    q = query.to(device)
    t = time.perf_counter()
    scores = [frame_scores(a, q, settings.score) for a in arrays]
    sync()
    decide_s = time.perf_counter() - t
    t = time.perf_counter()
    win = query_windows(n, int(settings.scales[0]), settings.query_segments)
    match = recognise(scores, segments, win, settings.aggregation, [len(arrays)])[len(arrays)]
    sync()
    combine_s = time.perf_counter() - t
    for seg, a, ts in zip(segments, arrays, train_s):
        print(f"scale {seg.name}: {a.n_svms} SVMs, {a.support.shape[0]} support vectors, C={a.c:g} "
              f"gamma={a.gamma_multiple:g} x unit, held-out accuracy {a.cv_accuracy:.3f}, training {ts:.1f} s")
    print(f"SVM training total: {sum(train_s):.1f} s (cross-validation included)")
    print(f"SVM scoring: decision functions {decide_s:.2f} s on {device}, Eq. 2-5 {combine_s:.2f} s")
    within = ((match.index - torch.arange(n).to(match.index.device)).abs() <= 2).float().mean().item()
    print(f"query frames answered within 2 frames of their own: {within:.3f}")

    if args.heads == "skip":
        return
    heads = instantiate(OmegaConf.load(ROOT / "conf" / "heads" / f"{args.heads}.yaml"))
    tilings = build_tilings(make_scales(6, 2.0, 5, offsets=4), n_frames=n)  # conf/scales/default: 20 heads
    views = None
    if heads.augment is not None:  # a gain and noise standing in for augmented renderings
        gv = torch.Generator().manual_seed(1)
        views = torch.stack([1.2 * x + 0.5 * torch.randn(x.shape, generator=gv) for _ in range(heads.augment.views)])
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        train_heads(x, tilings, heads, output_dir=out, resume=False, views=views,
                    trainer={"accelerator": "cpu", "enable_progress_bar": False, "enable_model_summary": False,
                             "num_sanity_val_steps": 0})
    print(f"LMNN heads (heads={args.heads}, 20 heads, to early stop) training: {time.perf_counter() - t:.1f} s")


if __name__ == "__main__":
    main()
