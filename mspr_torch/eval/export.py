"""Evaluation outputs, written atomically: metrics.json, PR-curve and match CSVs, console tables.

Every file goes through :func:`mspr_torch.files.atomic_open`, so a reader sees
either the old file or the complete new one, never a partial file. The column and key names are the ones benchmarks read;
see ``docs/metrics.md``.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from mspr_torch.eval.curves import PRCurve
from mspr_torch.eval.metrics import MethodMetrics, correct_matches
from mspr_torch.files import atomic_open
from mspr_torch.match import Match

DATASET_KEYS = ("name", "reference", "query", "n_reference", "n_query", "tolerance")
METHOD_KEYS = ("recall_at_100p", "auc", "ap", "recall_at_1", "n_queries", "n_with_ground_truth")
PR_CURVE_COLUMNS = ("method", "threshold", "precision", "recall")
MATCH_COLUMNS = ("method", "query", "reference", "cost", "correct", "speed")
TABLE_COLUMNS = (
    ("R@100P", "recall_at_100p"),
    ("AUC", "auc"),
    ("AP", "ap"),
    ("R@1", "recall_at_1"),
)


def write_metrics_json(
    path: str | Path,
    dataset: Mapping,
    methods: Mapping[str, Mapping | MethodMetrics],
    *,
    extra: Mapping | None = None,
) -> Path:
    """Write ``{"dataset": {...}, "methods": {name: {...}}}`` (plus ``extra`` top-level keys).

    Non-finite floats become ``null`` (strict JSON); tensors and numpy scalars become
    Python numbers.

    Args:
        path: destination ``metrics.json``.
        dataset: the dataset block, e.g. ``RoutePair.describe()``; needs the keys
            name, reference, query, n_reference, n_query, tolerance.
        methods: per method (e.g. ``"multi_scale"``) a :class:`MethodMetrics` or a dict
            with at least recall_at_100p, auc, ap, recall_at_1, n_queries,
            n_with_ground_truth; more keys are kept.
        extra: further top-level entries (e.g. run configuration); may not be named
            ``dataset`` or ``methods``.

    Returns:
        ``path``.
    """
    if not isinstance(dataset, Mapping):
        raise ValueError(f"dataset must be a dict, got {type(dataset).__name__}")
    missing = [k for k in DATASET_KEYS if k not in dataset]
    if missing:
        raise ValueError(
            f"dataset block is missing {missing}; it needs {list(DATASET_KEYS)} "
            f"(RoutePair.describe() gives them), got keys {sorted(dataset)}"
        )
    if not isinstance(methods, Mapping) or not methods:
        raise ValueError("methods must be a non-empty dict of method name -> metrics")
    block = {}
    for name, metrics in methods.items():
        entry = metrics.to_dict() if isinstance(metrics, MethodMetrics) else metrics
        if not isinstance(entry, Mapping):
            raise ValueError(
                f"methods[{name!r}] must be a dict or MethodMetrics, got {type(metrics).__name__}"
            )
        missing = [k for k in METHOD_KEYS if k not in entry]
        if missing:
            raise ValueError(
                f"methods[{name!r}] is missing {missing}; every method needs {list(METHOD_KEYS)}"
            )
        block[str(name)] = dict(entry)
    doc = {"dataset": dict(dataset), "methods": block}
    for key, value in (extra or {}).items():
        if key in doc:
            raise ValueError(f"extra may not override the {key!r} block")
        doc[key] = value
    text = json.dumps(_jsonable(doc), indent=2, allow_nan=False) + "\n"
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def write_pr_curves_csv(path: str | Path, curves: Mapping[str, PRCurve]) -> Path:
    """One row per method and curve point: method, threshold, precision, recall.

    The first row of each method is the start point (threshold ``-inf``, precision 1,
    recall 0).

    Args:
        path: destination CSV.
        curves: per method its :class:`PRCurve`.

    Returns:
        ``path``.
    """
    for name, curve in curves.items():
        if not isinstance(curve, PRCurve):
            raise ValueError(f"curves[{name!r}] must be a PRCurve, got {type(curve).__name__}")
    with atomic_open(path, "w") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(PR_CURVE_COLUMNS)
        for name, curve in curves.items():
            for t, p, r in zip(
                curve.thresholds.tolist(), curve.precision.tolist(), curve.recall.tolist()
            ):
                writer.writerow((name, repr(float(t)), repr(float(p)), repr(float(r))))
    return Path(path)


def write_matches_csv(
    path: str | Path, matches: Mapping[str, Match], ground_truth: torch.Tensor
) -> Path:
    """One row per method and query frame: method, query, reference, cost, correct, speed.

    Unanswered frames have reference -1, cost ``inf`` and correct 0; correct is 0/1.
    ``speed`` is the speed the answer was matched at (reference frames per query
    frame), empty for methods without one (single frames) and for unanswered frames.

    Args:
        path: destination CSV.
        matches: per method its :class:`Match` (Q hypotheses).
        ground_truth: (Q, R) bool.

    Returns:
        ``path``.
    """
    rows = {}
    for name, match in matches.items():
        if not isinstance(match, Match):
            raise ValueError(f"matches[{name!r}] must be a Match, got {type(match).__name__}")
        correct = correct_matches(match, ground_truth)  # checks shapes, NaN, indices
        index = match.index.detach().cpu().long()
        cost = torch.where(index >= 0, match.cost.detach().cpu().double(), math.inf)
        speed = [""] * len(index)
        if match.speed is not None:
            speed = [repr(round(v, 4)) if v == v else "" for v in match.speed.detach().cpu().double().tolist()]
        rows[name] = (index.tolist(), cost.tolist(), correct.int().tolist(), speed)
    with atomic_open(path, "w") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(MATCH_COLUMNS)
        for name, (index, cost, correct, speed) in rows.items():
            for q, (r, c, ok, v) in enumerate(zip(index, cost, correct, speed)):
                writer.writerow((name, q, r, repr(c), ok, v))
    return Path(path)


def format_table(methods: Mapping[str, Mapping | MethodMetrics], *, markdown: bool = False) -> str:
    """A short aligned table of methods x metrics (R@100P, AUC, AP, R@1, and R@5 if any).

    Args:
        methods: per method a :class:`MethodMetrics` or a metrics dict.
        markdown: a GitHub markdown table instead of plain aligned text.

    Returns:
        The table, one line per method, without a trailing newline.
    """
    entries = {
        name: m.to_dict() if isinstance(m, MethodMetrics) else dict(m)
        for name, m in methods.items()
    }
    columns = list(TABLE_COLUMNS)
    if any(e.get("recall_at_5") is not None for e in entries.values()):
        columns.append(("R@5", "recall_at_5"))
    header = ["method"] + [label for label, _ in columns]
    body = [[name] + [_fmt(e.get(key)) for _, key in columns] for name, e in entries.items()]
    widths = [max(len(row[i]) for row in [header] + body) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        padded = [
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths))
        ]
        return "| " + " | ".join(padded) + " |" if markdown else "  ".join(padded)

    lines = [line(header)]
    if markdown:
        lines.append("| " + " | ".join(
            ":" + "-" * (w - 1) if i == 0 else "-" * (w - 1) + ":" for i, w in enumerate(widths)
        ) + " |")
    else:
        lines.append("  ".join("-" * w for w in widths))
    lines += [line(row) for row in body]
    return "\n".join(lines)


def _fmt(value: object) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{float(value):.3f}"


def _jsonable(value: object) -> object:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (torch.Tensor, np.ndarray)):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
