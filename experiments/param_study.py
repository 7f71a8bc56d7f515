"""Parameter study of Chen et al. (2016, §5.2): number of scales x ratio between scales.

Runs the full pipeline (``mspr_torch.pipeline.train``) once per setting and seed, in this
process (features are cached on disk, so only the heads and the matching are redone),
then aggregates the runs into ``study.csv``, ``study.md``, ``study_r100p.png`` and
``study_auc.png`` with bootstrap intervals over query frames and a paired test of every
setting against the single smallest scale. How to read them: docs/parameter_studies.md.

    python experiments/param_study.py dataset=gardens_point dataset.reference=day_right \
        dataset.query=night_right features=pixels \
        [--counts 1,2,3,4,5,6] [--ratios 1,2,3,4,5] [--seeds 0] [--out DIR] [--resamples 1000]
    python experiments/param_study.py --quick          # CI: 2 settings, 2 epochs, small route

Scales come from conf/scales/paper.yaml: ``make_scales(smallest=6, ratio=2^(k/4),
count, offsets=4)``. Settings whose longest scale exceeds the route are reported as
``n/a`` instead of run. Finished runs (same overrides) are reused when the study is run
again with the same ``--out``; ``--force`` reruns them. Arguments with ``=`` are Hydra
overrides of conf/train.yaml; SeqSLAM is left out (``~baselines``) and per-run plots
are off unless given otherwise.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from datetime import datetime
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import DictConfig

#: The checkout this script belongs to: put first on sys.path, so that the script runs
#: from the project root with or without the package installed.
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mspr_torch.pipeline as pipeline  # noqa: E402
from mspr_torch.files import atomic_open  # noqa: E402
from mspr_torch.studies import (  # noqa: E402
    QueryOutcomes,
    StudySetting,
    aggregate_study,
    format_study_markdown,
    infeasible_reason,
    plot_study_rows,
    point_metrics,
    read_matches_csv,
    study_settings,
    write_study_csv,
)

log = logging.getLogger("param_study")

CONF_DIR = ROOT / "conf"
METHODS = ("multi_scale", "multi_scale_paper", "single_scale")
BASELINE_METHOD = "single_scale"
RUN_RECORD = "study_run.json"
#: Overrides the driver sets itself; the user may not give them.
RESERVED = ("scales", "seed", "paths.output_dir")
#: Overrides of every run unless the user gives the same key.
RUN_DEFAULTS = {
    "~baselines": "~baselines",
    "eval.plots": "eval.plots=false",
    "trainer.enable_progress_bar": "trainer.enable_progress_bar=false",
    "+trainer.enable_model_summary": "+trainer.enable_model_summary=false",
}
QUICK = {
    "counts": "1,2",
    "ratios": "4",
    "resamples": 200,
    "overrides": ["trainer.max_epochs=2"],
    # used only when no dataset is chosen on the command line
    "dataset": ["dataset=synthetic", "dataset.n_frames=200"],
}


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """Options and the Hydra overrides (every argument containing ``=`` that is not an option)."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--counts", help="numbers of scales, e.g. 1,2,3,4,5,6 (default; quick: 1,2)")
    p.add_argument(
        "--ratios", help="ratio exponents k of 2^(k/4), e.g. 1,2,3,4,5 (default; quick: 4)"
    )
    p.add_argument(
        "--seeds", default="0", help="run seeds (heads' initialisation and batches), e.g. 0,1,2"
    )
    p.add_argument("--smallest", type=float, default=6, help="smallest scale, frames (default 6)")
    p.add_argument("--offsets", type=int, default=4, help="offset tilings per scale (default 4)")
    p.add_argument(
        "--resamples",
        type=int,
        help="bootstrap resamples of the query frames (default 1000; quick: 200)",
    )
    p.add_argument("--level", type=float, default=0.95, help="interval coverage (default 0.95)")
    p.add_argument("--bootstrap-seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="study folder (default outputs/param_study/<date>)")
    p.add_argument("--force", action="store_true", help="rerun settings already finished in --out")
    p.add_argument("--no-plots", action="store_true", help="skip study_r100p.png and study_auc.png")
    p.add_argument("--quick", action="store_true", help="tiny study for CI (see QUICK)")
    args, rest = p.parse_known_args(argv)
    unknown = [a for a in rest if "=" not in a or a.startswith("--")]
    if unknown:
        p.error(f"unrecognised arguments {unknown}; Hydra overrides look like key=value")
    for o in rest:
        key = o.lstrip("+~").split("=")[0]
        if any(key == r or key.startswith(r + ".") for r in RESERVED):
            p.error(
                f"{o!r}: the study sets scales, seed and paths.output_dir itself; use --counts, "
                f"--ratios, --smallest, --offsets, --seeds, --out"
            )
    if args.quick:
        args.counts = args.counts or QUICK["counts"]
        args.ratios = args.ratios or QUICK["ratios"]
        args.resamples = args.resamples or QUICK["resamples"]
        chosen = {o.split("=")[0] for o in rest}
        dataset = (
            []
            if any(k == "dataset" or k.startswith("dataset.") for k in chosen)
            else QUICK["dataset"]
        )
        rest = dataset + [o for o in QUICK["overrides"] if o.split("=")[0] not in chosen] + rest
    args.counts = _ints(args.counts or "1,2,3,4,5,6", "--counts")
    args.ratios = _ints(args.ratios or "1,2,3,4,5", "--ratios")
    args.seeds = _ints(args.seeds, "--seeds")
    args.resamples = args.resamples or 1000
    return args, rest


def _ints(text: str, name: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"{name} must be comma-separated integers, got {text!r}") from None
    if not values:
        raise SystemExit(f"{name} is empty")
    return values


def run_overrides(user: list[str]) -> list[str]:
    """The user's overrides plus the study's per-run defaults whose key the user did not set."""
    given = {o.split("=")[0].lstrip("+~") for o in user}
    return user + [o for key, o in RUN_DEFAULTS.items() if key.lstrip("+~") not in given]


def compose_cfg(overrides: list[str]) -> DictConfig:
    with initialize_config_dir(
        config_dir=str(CONF_DIR), version_base="1.3", job_name="param_study"
    ):
        return compose("train", overrides=overrides)


def setting_overrides(
    st: StudySetting, seed: int, smallest: float, offsets: int, out: Path
) -> list[str]:
    return [
        "scales=paper",
        f"scales.scales.smallest={smallest:g}",
        f"scales.scales.ratio={st.ratio!r}",
        f"scales.scales.count={st.count}",
        f"scales.scales.offsets={offsets}",
        f"seed={seed}",
        f"paths.output_dir={out}",
    ]


def run_setting(
    st: StudySetting, seed: int, base: list[str], args: argparse.Namespace, run_dir: Path
) -> str | None:
    """Run one setting and seed into ``run_dir``, or reuse it; None, or why it was skipped."""
    overrides = base + setting_overrides(st, seed, args.smallest, args.offsets, run_dir)
    record = run_dir / RUN_RECORD
    if not args.force and record.is_file() and (run_dir / "matches.csv").is_file():
        done = json.loads(record.read_text())
        if done.get("overrides") == overrides:
            log.info("sizes %s seed %d: reusing %s", list(st.sizes), seed, run_dir)
            return done.get("skipped")
    cfg = compose_cfg(overrides)
    t0 = time.perf_counter()
    skipped = None
    try:
        pipeline.train(cfg)
    except ValueError as err:  # build_tilings: "scale S frames is longer than the reference route"
        if "longer than" not in str(err):
            raise
        skipped = f"n/a ({err})"
        log.warning("sizes %s: %s", list(st.sizes), skipped)
    else:
        metrics = json.loads((run_dir / cfg.eval.metrics_json).read_text())["methods"]
        dropped = [s for s in st.sizes if f"single_scale_s{s:g}" not in metrics]
        if dropped:  # run_methods drops windows longer than a (resampled) traverse
            skipped = f"n/a (scales {dropped} longer than a traverse were dropped by the run)"
            log.warning("sizes %s: %s", list(st.sizes), skipped)
    log.info("sizes %s seed %d: %.1f s", list(st.sizes), seed, time.perf_counter() - t0)
    with atomic_open(record) as f:
        json.dump({"overrides": overrides, "skipped": skipped}, f, indent=2)
    return skipped


def load_outcomes(
    run_dir: Path, has_gt: torch.Tensor, methods: tuple[str, ...]
) -> dict[str, QueryOutcomes]:
    """The run's per-query outcomes, checked against the metrics it exported."""
    outcomes = read_matches_csv(run_dir / "matches.csv", has_gt, methods)
    exported = json.loads((run_dir / "metrics.json").read_text())["methods"]
    for name, o in outcomes.items():
        mine, theirs = point_metrics(o), exported[name]
        for key, value in (("recall_at_100p", mine.r100p), ("auc", mine.auc)):
            if not math.isclose(value, theirs[key], rel_tol=1e-9, abs_tol=1e-12):
                raise ValueError(
                    f"{run_dir}: {name} {key} from matches.csv is {value} but metrics.json says "
                    f"{theirs[key]}; the ground truth of the study differs from the run's"
                )
    return outcomes


def main(argv: list[str] | None = None) -> Path:
    """Run the study; returns the study folder."""
    args, user = parse_args(sys.argv[1:] if argv is None else argv)
    out = args.out or ROOT / "outputs" / "param_study" / datetime.now().strftime(
        "%Y-%m-%d_%H-%M-%S"
    )
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    base = run_overrides(user)
    counts = sorted(set(args.counts) | {1})  # count 1 is the baseline of the paired test
    settings = study_settings(counts, args.ratios, smallest=args.smallest, offsets=args.offsets)
    baseline_sizes = settings[0].sizes

    cfg = compose_cfg(base + ["scales=paper", f"paths.output_dir={out}"])
    if cfg.scales.unit != "frames":
        raise SystemExit(
            "the study sweeps scales in frames (conf/scales/paper.yaml); drop scales.unit"
        )
    pair = instantiate(cfg.dataset)
    has_gt = pair.ground_truth.any(dim=1)
    route_frames = min(len(pair.reference), len(pair.query))
    title = f"{pair.name}: {pair.reference.name} -> {pair.query.name}, features={cfg.features.name}"
    log.info(
        "%s: %d reference, %d query frames; %d settings x %d seeds",
        title,
        len(pair.reference),
        len(pair.query),
        len({s.sizes for s in settings}),
        len(args.seeds),
    )

    results: dict[tuple, dict | str] = {}
    for st in settings:
        if st.sizes in results:
            continue
        reason = infeasible_reason(st, route_frames)
        if reason is not None:
            log.info("sizes %s: %s", list(st.sizes), reason)
            results[st.sizes] = reason
            continue
        per_seed: dict[int, dict[str, QueryOutcomes]] = {}
        for seed in args.seeds:
            run_dir = out / "runs" / f"seed{seed}_s{'-'.join(f'{s:g}' for s in st.sizes)}"
            skipped = run_setting(st, seed, base, args, run_dir)
            if skipped is not None:
                results[st.sizes] = skipped
                break
            per_seed[seed] = load_outcomes(run_dir, has_gt, METHODS)
        else:
            results[st.sizes] = per_seed

    t0 = time.perf_counter()
    rows = aggregate_study(
        settings,
        results,
        methods=METHODS,
        baseline_sizes=baseline_sizes,
        baseline_method=BASELINE_METHOD,
        n_resamples=args.resamples,
        level=args.level,
        seed=args.bootstrap_seed,
    )
    log.info("bootstrap (%d resamples): %.1f s", args.resamples, time.perf_counter() - t0)
    write_study_csv(out / "study.csv", rows)
    seeds = ",".join(map(str, args.seeds))
    md = format_study_markdown(
        rows,
        title=f"Parameter study, {title}, seeds {seeds}",
        baseline=f"{BASELINE_METHOD} at the smallest scale {baseline_sizes[0]:g} alone, same seeds",
        n_resamples=args.resamples,
        level=args.level,
    )
    with atomic_open(out / "study.md") as f:
        f.write(md)
    if not args.no_plots:
        plot_study_rows(
            rows, out, title=title, baseline_sizes=baseline_sizes, level=args.level,
            baseline_method=BASELINE_METHOD,
        )
    print(md)
    print(f"study: {out}")
    return out


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    main()
