"""Learned heads against the Euclidean metric, on every real pair; the README heads table.

    python benchmarks/bench_learned_heads.py                     # every pair, both head settings
    python benchmarks/bench_learned_heads.py --pairs nordland_ws gp_dl_nr
    python benchmarks/bench_learned_heads.py --reuse             # keep runs already in --out
    python benchmarks/bench_learned_heads.py --update-readme     # rewrite the table between the markers
    python benchmarks/bench_learned_heads.py --quick             # one short pair (CI)

Each (pair, head setting) is one full ``train.py`` run (in-process, same configs):
``heads=lmnn`` (the default: trained for appearance change) and ``heads=paper`` (LMNN on
the reference alone, as published). ``multi_scale_euclidean`` (the same verification on
the PCA features, no learning) and SeqSLAM come from the default run. Figures are R@100P
and AUC with 95 % percentile bootstrap intervals over query frames (200 resamples, the
same for every method), the single-frame nearest-neighbour R@1 on the PCA features and
on each setting's finest learned head, and the seconds the head training took.
The multi-traverse rows train on more than one traverse of the reference's route
(``dataset.train_traverses``, ``dataset.train_conditions``); their query is never among them.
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
from hydra.utils import instantiate  # noqa: E402

import mspr_torch.pipeline.recipes as recipes  # noqa: E402
from mspr_torch.files import atomic_write_json, write_marked_block  # noqa: E402
from mspr_torch.paths import data_root  # noqa: E402
from mspr_torch.studies import (  # noqa: E402
    bootstrap_indices,
    percentile_interval,
    read_matches_csv,
    resample_metrics,
)

NORDLAND = data_root() / "nordland_dev"
PAIRS = {
    "nordland_sw": ["dataset=folders", f"dataset.reference_dir={NORDLAND / 'summer'}",
                    f"dataset.query_dir={NORDLAND / 'winter'}", "+dataset.name=nordland"],
    "nordland_ws": ["dataset=folders", f"dataset.reference_dir={NORDLAND / 'winter'}",
                    f"dataset.query_dir={NORDLAND / 'summer'}", "+dataset.name=nordland"],
    "gp_dl_dr": ["dataset=gardens_point", "dataset.reference=day_left", "dataset.query=day_right"],
    "gp_dr_nr": ["dataset=gardens_point", "dataset.reference=day_right", "dataset.query=night_right"],
    "gp_dl_nr": ["dataset=gardens_point", "dataset.reference=day_left", "dataset.query=night_right"],
    "gp_dl+dr_nr": ["dataset=gardens_point", "dataset.reference=day_left", "dataset.query=night_right",
                    "dataset.train_traverses=[day_right]"],
    "corridor": ["dataset=corridor"],
    "demo": ["dataset=synthetic"],
    "demo+dusk": ["dataset=synthetic", "dataset.train_conditions=[0.5]"],
}
LABELS = {
    "nordland_sw": "Nordland summer→winter",
    "nordland_ws": "Nordland winter→summer",
    "gp_dl_dr": "GP day_left→day_right",
    "gp_dr_nr": "GP day_right→night_right",
    "gp_dl_nr": "GP day_left→night_right",
    "gp_dl+dr_nr": "GP day_left (+ day_right to train)→night_right",
    "corridor": "Corridor",
    "demo": "demo route",
    "demo+dusk": "demo route (+ a dusk-0.5 traverse to train)",
}
SETTINGS = {"default": ["heads=lmnn"], "paper": ["heads=paper"]}
#: Methods each setting's run keeps (the others are dropped to save time).
KEEP = {"default": ("multi_scale", "multi_scale_euclidean", "nearest_neighbour", "nearest_neighbour_learned",
                    "seqslam"),
        "paper": ("multi_scale", "nearest_neighbour_learned")}
ALL_METHODS = ("multi_scale", "multi_scale_paper", "multi_scale_euclidean", "single_scale", "nearest_neighbour",
               "nearest_neighbour_learned", "seqslam")
N_RESAMPLES = 200
README_BEGIN = "<!-- heads:begin -->"
README_END = "<!-- heads:end -->"


def run_one(overrides: list[str], out: Path, reuse: bool) -> dict:
    """One train.py run into ``out``; returns its metrics, bootstrap intervals and head-training time."""
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[*overrides, f"paths.output_dir={out}"])
    timing_file = out / "bench_timing.json"
    if not (reuse and (out / "metrics.json").is_file() and timing_file.is_file()):
        spent = {}
        train_heads = recipes.train_heads

        def timed_train_heads(*args, **kwargs):
            t = time.perf_counter()
            try:
                return train_heads(*args, **kwargs)
            finally:
                spent["heads_s"] = time.perf_counter() - t

        recipes.train_heads = timed_train_heads
        t0 = time.perf_counter()
        try:
            recipes.train(cfg)
        finally:
            recipes.train_heads = train_heads
        atomic_write_json(timing_file, {**spent, "run_s": time.perf_counter() - t0})
    metrics = json.loads((out / "metrics.json").read_text())["methods"]
    pair = instantiate(cfg.dataset)
    outcomes = read_matches_csv(out / "matches.csv", pair.has_ground_truth,
                                methods=[m for m in metrics if m in ALL_METHODS])
    idx = bootstrap_indices(len(pair.query), N_RESAMPLES, seed=0)
    intervals = {}
    for name, outcome in outcomes.items():
        s = resample_metrics([outcome], idx)
        r, a = percentile_interval(s.r100p, s.r100p_samples), percentile_interval(s.auc, s.auc_samples)
        intervals[name] = {"r100p": [r.value, r.lo, r.hi], "auc": [a.value, a.lo, a.hi], "r1": s.r1}
    return {"intervals": intervals, "timing": json.loads(timing_file.read_text())}


def _cell(iv: dict) -> str:
    r, a = iv["r100p"], iv["auc"]
    return f"{r[0]:.3f} [{r[1]:.2f}, {r[2]:.2f}] / {a[0]:.3f} [{a[1]:.2f}, {a[2]:.2f}]"


def markdown(results: dict) -> str:
    head = ("| pair | `multi_scale`, default heads | `multi_scale`, `heads=paper` | `multi_scale_euclidean` "
            "| seqslam | NN R@1: PCA / default / paper | head training s: default / paper |")
    lines = [head, "|" + "---|" * 7]
    for pair, res in results.items():
        d, p = res["default"]["intervals"], res["paper"]["intervals"]
        nn = (f"{d['nearest_neighbour']['r1']:.3f} / {d['nearest_neighbour_learned']['r1']:.3f} / "
              f"{p['nearest_neighbour_learned']['r1']:.3f}")
        secs = f"{res['default']['timing']['heads_s']:.0f} / {res['paper']['timing']['heads_s']:.0f}"
        cells = [_cell(d["multi_scale"]), _cell(p["multi_scale"]), _cell(d["multi_scale_euclidean"]),
                 _cell(d["seqslam"])]
        r100 = [d["multi_scale"]["r100p"][0], p["multi_scale"]["r100p"][0], d["multi_scale_euclidean"]["r100p"][0]]
        for i in range(3):
            if r100[i] == max(r100):  # ties: every one of them
                cells[i] = f"**{cells[i]}**"
        lines.append(f"| {LABELS[pair]} | " + " | ".join(cells) + f" | {nn} | {secs} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", nargs="+", default=list(PAIRS), choices=list(PAIRS))
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench_learned_heads")
    ap.add_argument("--reuse", action="store_true", help="keep finished runs found in --out")
    ap.add_argument("--update-readme", action="store_true")
    ap.add_argument("--quick", action="store_true", help="Corridor, pixels, 2 epochs (CI)")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides for every run")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)

    extra = ["trainer.enable_progress_bar=false", "eval.plots=false", *args.overrides]
    pairs = {k: PAIRS[k] for k in args.pairs}
    if args.quick:
        pairs = {"corridor": PAIRS["corridor"]}
        extra += ["features=pixels", "trainer.max_epochs=2"]
    t0 = time.time()
    results = {}
    for pair, pair_overrides in pairs.items():
        results[pair] = {}
        for setting, setting_overrides in SETTINGS.items():
            drop = [f"~methods.{m}" for m in ALL_METHODS if m not in KEEP[setting]]
            out = args.out / f"{pair}_{setting}"
            results[pair][setting] = run_one([*pair_overrides, *setting_overrides, *drop, *extra], out,
                                             args.reuse)
            print(f"{pair} {setting}: multi_scale {_cell(results[pair][setting]['intervals']['multi_scale'])}",
                  flush=True)
    table = markdown(results)
    machine = {"cores": os.cpu_count(), "python": platform.python_version(),
               "torch": __import__("torch").__version__, "platform": platform.platform(),
               "command": " ".join(sys.argv), "seconds": round(time.time() - t0, 1)}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "learned_heads.json", {"machine": machine, "results": results})
    print("\nR@100P [95 % CI] / AUC [95 % CI] (bold: best R@100P of the three multi-scale columns, ties all bold)\n")
    print(table)
    print(f"\n{machine}")
    if args.update_readme:
        readme = ROOT / "README.md"
        write_marked_block(readme, README_BEGIN, README_END,
                           f"{table}\n\n<sub>`{machine['command']}` — {machine['cores']} CPU cores, "
                           f"torch {machine['torch']}, Gist features, {machine['seconds']:.0f} s.</sub>")
        print(f"updated {readme}")


if __name__ == "__main__":
    main()
