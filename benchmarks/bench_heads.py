"""Benchmark: train 24 LMNN heads (6 scales x 4 offsets) to early stop with train_heads.

Features are random but structured like a traverse: a smooth random walk in
feature space plus per-frame noise, so neighbouring frames are similar and place
fields are separable only partly, as in real routes.

    python benchmarks/bench_heads.py                 # 9,600 frames x 300-d, to early stop
    python benchmarks/bench_heads.py --quick         # CI: 960 frames x 64-d, 3 epochs
    python benchmarks/bench_heads.py --device cuda

Prints time per epoch, epochs run, total time, the wall time of each stage (target
selection, impostor-candidate searches, validation k-NN, and the optimizer steps
with everything else), peak memory (CPU: peak RSS and tracemalloc peak of Python
allocations; CUDA: torch.cuda.max_memory_allocated) and the held-out accuracy
before and after training. The candidate searches adapt their interval
(``--refresh-tolerance``; negative for a fixed ``--refresh-every``).

    python benchmarks/bench_heads.py --max-epochs 10 --patience 100   # steady-state epochs
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import logging
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mspr_torch import matmul  # noqa: E402
from mspr_torch.heads import HeadBank, LMNNLoss  # noqa: E402
from mspr_torch.scales import build_tilings, make_scales  # noqa: E402
from mspr_torch.training import (  # noqa: E402
    HeadTraining,
    RefreshSchedule,
    knn_accuracy,
    split_reference,
    train_heads,
)
from mspr_torch.training import module as trainer_module  # noqa: E402


def walk_features(n: int, p: int, seed: int = 0, step: float = 0.3, noise: float = 0.5) -> torch.Tensor:
    """(n, p) smooth random walk plus per-frame noise."""
    g = torch.Generator().manual_seed(seed)
    walk = torch.cumsum(step * torch.randn(n, p, generator=g), 0)
    return walk + noise * torch.randn(n, p, generator=g)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small problem, 3 epochs (CI)")
    ap.add_argument("--device", default="cpu", help="cpu | cuda")
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--dim", type=int, default=None)
    ap.add_argument("--max-epochs", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=2048)
    ap.add_argument("--patience", type=int, default=3)
    ap.add_argument("--lr", type=float, default=1e-2)
    ap.add_argument("--max-candidates", type=int, default=64, help="impostor candidates K; 0: dense every step")
    ap.add_argument("--candidate-slack", type=float, default=1.0)
    ap.add_argument("--refresh-every", type=int, default=1, help="epochs between dense impostor searches")
    ap.add_argument("--refresh-tolerance", type=float, default=None,
                    help="adapt the interval: double it while a set misses <= this fraction of active terms; "
                         "negative: fixed --refresh-every (default 1e-3; with --heads, the preset's schedule)")
    ap.add_argument("--max-refresh-every", type=int, default=8)
    ap.add_argument("--heads", choices=["lmnn", "paper"], default=None,
                    help="train with conf/heads/<name>.yaml as the pipeline does (default scales, 20 heads; "
                         "lmnn: 2 views per frame, a gain and noise standing in for augmented renderings); "
                         "3,576 frames x 96-d unless given")
    ap.add_argument("--cpu-matmul", default="auto", choices=matmul.BACKENDS,
                    help="library of large CPU products (mspr_torch.matmul): searches and validation")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    matmul.set_cpu_matmul(args.cpu_matmul)

    preset = args.heads is not None
    n = args.frames or (960 if args.quick else 3576 if preset else 9600)
    p = args.dim or (64 if args.quick else 96 if preset else 300)
    max_epochs = args.max_epochs or (3 if args.quick else 100)
    device = torch.device(args.device)
    scales = make_scales(6, 2.0, 5 if preset else 6, offsets=4)  # 6 .. 96 (20 heads) or 192 frames (24)
    tilings = build_tilings(scales, n_frames=n)
    x = walk_features(n, p).to(device)
    x = x / (x[1:] - x[:-1]).pow(2).sum(1).mean().sqrt()  # mean adjacent-frame sq. distance = 1
    views = None
    if preset:
        from hydra.utils import instantiate
        from omegaconf import OmegaConf

        node = OmegaConf.load(Path(__file__).resolve().parent.parent / "conf" / "heads" / f"{args.heads}.yaml")
        settings = instantiate(node)
        if args.refresh_tolerance is not None:  # the schedule of the preset, adapted as asked
            settings = dataclasses.replace(settings, refresh=RefreshSchedule(
                every=args.refresh_every, tolerance=None if args.refresh_tolerance < 0 else args.refresh_tolerance,
                max_every=max(args.refresh_every, args.max_refresh_every)))
        if settings.augment is not None:
            g = torch.Generator().manual_seed(1)
            views = torch.stack([1.2 * x.cpu() + 0.5 * torch.randn(x.shape, generator=g)
                                 for _ in range(settings.augment.views)]).to(device)

    tr, va = split_reference(n, 5)
    labels = torch.stack([t.labels for t in tilings]).to(device)

    def heldout(bank: HeadBank) -> float:
        with torch.no_grad():
            return knn_accuracy(bank.embed(x[va]), bank.embed(x[tr]), labels[:, va], labels[:, tr]).mean().item()

    acc0 = heldout(HeadBank(scales, p).to(device))
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    if not preset:
        loss = LMNNLoss(k_targets=3, max_candidates=args.max_candidates or None,
                        candidate_slack=args.candidate_slack)
        tolerance = 1e-3 if args.refresh_tolerance is None else args.refresh_tolerance
        refresh = RefreshSchedule(every=args.refresh_every, tolerance=None if tolerance < 0 else tolerance,
                                  max_every=max(args.refresh_every, args.max_refresh_every))
        adam = functools.partial(torch.optim.Adam, lr=args.lr)
        settings = HeadTraining(loss=loss, refresh=refresh, optimizer=adam, batch_size=args.batch_size,
                                patience=args.patience)
    loss = settings.loss
    # wall time of the stages other than the steps
    spent = {"target selection": 0.0, "candidate searches": 0.0, "validation k-NN": 0.0}

    def timed(fn, key):
        def wrapper(*a, **kw):
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spent[key] += time.perf_counter() - t
        return wrapper

    trainer_module.select_target_neighbours = timed(trainer_module.select_target_neighbours, "target selection")
    trainer_module.knn_accuracy = timed(trainer_module.knn_accuracy, "validation k-NN")
    loss.find_candidates = timed(loss.find_candidates, "candidate searches")
    tracemalloc.start()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        bank = train_heads(
            x, tilings, settings, output_dir=out, resume=False, views=views,
            trainer={"accelerator": "gpu" if device.type == "cuda" else "cpu",
                     "max_epochs": max_epochs, "enable_progress_bar": False,
                     "enable_model_summary": False, "log_every_n_steps": 1,
                     "num_sanity_val_steps": 0},
        )
        done = json.loads((Path(out) / "heads_done.json").read_text())
        metrics = list(csv.DictReader(open(Path(out) / "logs" / "version_0" / "metrics.csv")))
    total = time.perf_counter() - t0
    _, py_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    epochs = done["epochs"]
    print("command: python " + " ".join(sys.argv))
    print(f"problem: {n} frames x {p}-d, {bank.n_heads} heads, batch {settings.batch_size}, "
          f"views {0 if views is None else views.shape[0]}, device {device}"
          + (f", CPU products by {matmul.cpu_matmul_backend()}" if device.type == "cpu" else "")
          + (f", heads={args.heads} (target on 2 CPU cores: 3,576 frames, 20 heads in <= 45 s)" if preset else ""))
    print(f"epochs: {epochs} (early stopped: {done['early_stopped']}), steps: {done['global_step']}")
    print(f"total: {total:.1f} s, per epoch: {total / max(1, epochs):.2f} s "
          f"(including validation and impostor searches)")
    other = total - sum(spent.values())
    print("time: " + ", ".join(f"{k} {v:.1f} s" for k, v in spent.items())
          + f", steps and the rest {other:.1f} s ({other / max(1, done['global_step']):.2f} s per step)")
    missed = [float(r["train/impostors_missed_previous"]) for r in metrics if r.get("train/impostors_missed_previous")]
    cands = [int(float(r["train/candidates"])) for r in metrics if r.get("train/candidates")]
    if cands:
        print(f"impostor searches: {len(cands)}, K per search: {cands}")
        print(f"active hinge terms missed by the previous set, per search: "
              f"{', '.join(f'{m:.2e}' for m in missed)}")
    print(f"held-out 1-NN place-field accuracy: euclidean {acc0:.4f} -> trained {heldout(bank):.4f}")
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory: RSS {rss_mb:.0f} MiB, tracemalloc (Python objects) {py_peak / 2**20:.1f} MiB")
    if device.type == "cuda":
        print(f"peak CUDA memory: {torch.cuda.max_memory_allocated(device) / 2**20:.0f} MiB")


if __name__ == "__main__":
    main()
