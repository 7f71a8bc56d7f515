"""Accuracy of every method when the query is driven at another speed than the reference.

    python benchmarks/bench_speed.py                          # Nordland summer->winter, 6 variants
    python benchmarks/bench_speed.py --pairs nordland_sw gp_day corridor demo
    python benchmarks/bench_speed.py --variants equal 1.5x stop20 burst
    python benchmarks/bench_speed.py speed_search.when=never  # Hydra overrides for every run
    python benchmarks/bench_speed.py --quick                  # Nordland 300 frames, pixels (CI)

For each pair the heads are trained once at equal speed (``pipeline.train``, written to
``<out>/<pair>/train``); each variant (:mod:`mspr_torch.data.variants`: frames of the
query dropped or repeated, ground truth carried along) is then evaluated with that
checkpoint (``pipeline.evaluate``, ``<out>/<pair>/<variant>``): the eval config's
``dataset`` becomes a ``load_speed_variant`` node wrapping the pair's own dataset node.
Variant queries drop their positions and odometry (``drop_distance=True``), so no run
resamples by distance (which would undo the speed change; only the demo route has
them). The summary is printed as a markdown table and saved as ``speed.json``.

Put Hydra overrides before the options (or after ``--``): they apply to training and to
every evaluation; keys the configs lack need Hydra's ``+`` prefix.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hydra import compose, initialize_config_dir  # noqa: E402
from omegaconf import DictConfig, open_dict  # noqa: E402

import mspr_torch.pipeline as pipeline  # noqa: E402
from mspr_torch.data.variants import variant_frames  # noqa: E402
from mspr_torch.files import atomic_write_json  # noqa: E402
from mspr_torch.paths import data_root  # noqa: E402

NORDLAND = data_root() / "nordland_dev"
PAIRS = {
    "nordland_sw": ["dataset=folders", f"dataset.reference_dir={NORDLAND / 'summer'}",
                    f"dataset.query_dir={NORDLAND / 'winter'}", "dataset.tolerance_frames=2",
                    "+dataset.name=nordland"],
    "nordland_ws": ["dataset=folders", f"dataset.reference_dir={NORDLAND / 'winter'}",
                    f"dataset.query_dir={NORDLAND / 'summer'}", "dataset.tolerance_frames=2",
                    "+dataset.name=nordland"],
    "gp_day": ["dataset=gardens_point", "dataset.reference=day_left", "dataset.query=day_right"],
    "corridor": ["dataset=corridor"],
    "demo": ["dataset=synthetic"],
}
LABELS = {
    "nordland_sw": "Nordland summer→winter",
    "nordland_ws": "Nordland winter→summer",
    "gp_day": "GP day_left→day_right",
    "corridor": "Corridor",
    "demo": "demo (synthetic)",
}
#: Each variant: the keyword arguments of load_speed_variant (kind + profile parameters).
VARIANTS = {
    "equal": {"kind": "constant", "speed": 1.0},
    "0.75x": {"kind": "constant", "speed": 0.75},
    "1.33x": {"kind": "constant", "speed": 4 / 3},
    "1.5x": {"kind": "constant", "speed": 1.5},
    "smooth": {"kind": "smooth", "speed_lo": 0.7, "speed_hi": 1.4, "period_frames": 300},
    "stop20": {"kind": "stop", "stop_frames": 20},
    "burst": {"kind": "burst", "speed": 2.5, "burst_frames": 5, "every_frames": 200,
              "first_frame": 100},
}
DEFAULT_VARIANTS = ["equal", "0.75x", "1.33x", "1.5x", "smooth", "stop20"]
METHODS = ("multi_scale", "multi_scale_paper", "multi_scale_euclidean", "single_scale_best",
           "seqslam")
QUICK_MAX_FRAMES = 300


def compose_config(name: str, overrides: list[str]) -> DictConfig:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


def wrap_dataset(cfg: DictConfig, variant: dict, max_frames: int | None,
                 drop_distance: bool = True) -> None:
    """Replace ``cfg.dataset`` by a ``load_speed_variant`` node around it (in place)."""
    with open_dict(cfg):
        cfg.dataset = {"_target_": "mspr_torch.data.variants.load_speed_variant",
                       "base": cfg.dataset, "max_frames": max_frames,
                       "drop_distance": drop_distance, **variant}


def train_pair(overrides: list[str], out: Path, max_frames: int | None, reuse: bool) -> float:
    """Train at equal speed into ``out`` (skipped with ``reuse`` when its checkpoint exists)."""
    if reuse and (out / "heads.ckpt").is_file():
        print(f"reusing {out / 'heads.ckpt'}")
        return 0.0
    t = time.time()
    cfg = compose_config("train", [*overrides, f"paths.output_dir={out}"])
    if max_frames is not None:  # the same first frames as the variants, query as recorded
        wrap_dataset(cfg, VARIANTS["equal"], max_frames, drop_distance=False)
    pipeline.train(cfg)
    return time.time() - t


def eval_variant(overrides: list[str], checkpoint: Path, variant: dict, max_frames: int | None,
                 out: Path) -> dict:
    """Evaluate ``checkpoint`` on the variant; the run's metrics.json."""
    cfg = compose_config("eval", [*overrides, f"checkpoint={checkpoint}",
                                  f"paths.output_dir={out}"])
    wrap_dataset(cfg, variant, max_frames)
    pipeline.evaluate(cfg)
    return json.loads((out / "metrics.json").read_text())


def summary(metrics: dict) -> dict:
    """R@100P and AUC per method of a metrics.json (plus S of single_scale_best)."""
    out = {}
    for name, m in metrics["methods"].items():
        out[name] = {"recall_at_100p": m["recall_at_100p"], "auc": m["auc"]}
        if "window_length" in m:
            out[name]["window_length"] = m["window_length"]
    return out


def markdown(results: list[dict]) -> str:
    head = "| pair | variant | Q | v | " + " | ".join(METHODS) + " | Δ multi_scale vs equal |"
    lines = [head, "|" + "---|" * (len(METHODS) + 5)]
    equal = {r["pair"]: r["methods"].get("multi_scale") for r in results if r["variant"] == "equal"}
    for r in results:
        m = r["methods"]
        cells = []
        for k in METHODS:
            if k not in m:
                cells.append("–")
                continue
            cell = f"{m[k]['recall_at_100p']:.2f} / {m[k]['auc']:.2f}"
            if k == "single_scale_best" and "window_length" in m[k]:
                cell += f" (S={m[k]['window_length']})"
            cells.append(cell)
        ref, ms = equal.get(r["pair"]), m.get("multi_scale")
        gap = "–" if ref is None or ms is None else (
            f"{ms['recall_at_100p'] - ref['recall_at_100p']:+.2f} / {ms['auc'] - ref['auc']:+.2f}")
        row = f"| {r['label']} | {r['variant']} | {r['n_query']} | {r['mean_speed']:.2f} | "
        lines.append(row + " | ".join(cells) + f" | {gap} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", nargs="+", default=["nordland_sw"], choices=list(PAIRS))
    ap.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=list(VARIANTS),
                    help="'equal' is always run: the gaps are measured against it")
    ap.add_argument("--features", default="gist")
    ap.add_argument("--max-frames", type=int, default=None,
                    help="keep only the first frames of both traverses (training and variants)")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench_speed")
    ap.add_argument("--plots", action="store_true", help="write each run's figures (off: faster)")
    ap.add_argument("--reuse-training", action="store_true",
                    help="reuse <out>/<pair>/train/heads.ckpt when it exists (no training)")
    ap.add_argument("--quick", action="store_true",
                    help=f"nordland_sw, first {QUICK_MAX_FRAMES} frames, pixels, 2 epochs, "
                         "equal + 1.33x (CI)")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides for every run")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    print("command:", " ".join([sys.executable, *sys.argv]))

    extra = ["trainer.enable_progress_bar=false", f"features={args.features}"]
    if not args.plots:
        extra.append("eval.plots=false")
    pairs, variants, max_frames = args.pairs, list(args.variants), args.max_frames
    if args.quick:
        pairs, variants, max_frames = ["nordland_sw"], ["equal", "1.33x"], QUICK_MAX_FRAMES
        extra += ["trainer.max_epochs=2", "features=pixels"]
    extra += args.overrides  # last, so the user's win
    variants = ["equal", *(v for v in variants if v != "equal")]

    results = []
    t0 = time.time()
    for pair in pairs:
        overrides = [*PAIRS[pair], *extra]
        train_dir = args.out / pair / "train"
        train_s = train_pair(overrides, train_dir, max_frames, args.reuse_training)
        base_q = None  # Q of the query as recorded: the equal-speed run comes first
        for name in variants:
            variant = VARIANTS[name]
            t = time.time()
            run_dir = args.out / pair / name
            metrics = eval_variant(overrides, train_dir, variant, max_frames, run_dir)
            base_q = metrics["dataset"]["n_query"] if base_q is None else base_q
            frames = variant_frames(base_q, **variant)
            results.append({
                "pair": pair, "label": LABELS[pair], "variant": name, "params": variant,
                "query": metrics["dataset"]["query"], "n_query": metrics["dataset"]["n_query"],
                "mean_speed": round(float(frames[-1]) / max(len(frames) - 1, 1), 4),
                "train_seconds": round(train_s, 1), "seconds": round(time.time() - t, 1),
                "run_dir": str(run_dir), "methods": summary(metrics),
            })
    table = markdown(results)
    machine = {"cores": os.cpu_count(), "python": platform.python_version(),
               "torch": __import__("torch").__version__, "platform": platform.platform(),
               "command": " ".join(sys.argv), "seconds": round(time.time() - t0, 1)}
    atomic_write_json(args.out / "speed.json", {"machine": machine, "results": results})
    print("\nR@100P / AUC per method on speed variants of the query (v: mean speed, recorded "
          "query frames per variant frame); heads trained at equal speed; Δ: multi_scale "
          f"minus its equal-speed figure. Saved {args.out / 'speed.json'}\n")
    print(table)
    print(f"\n{machine}")


if __name__ == "__main__":
    main()
