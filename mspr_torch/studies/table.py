"""The study table: one row per setting and method, written as ``study.csv`` and ``study.md``.

The CSV holds every number (empty cells for NaN); the markdown shows count x ratio
grids of one method, then every row. Reading guide: ``docs/parameter_studies.md``.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path

from mspr_torch.files import atomic_open
from mspr_torch.studies.grid import RATIO_ROOT, ratio_from_exponent


@dataclass(frozen=True, kw_only=True)
class StudyRow:
    """One row of ``study.csv``: one method in one setting (metrics NaN when skipped).

    The fields are the columns of ``study.csv``, in column order (:data:`STUDY_COLUMNS`
    is read from them). p-values compare with the baseline (NaN for the baseline itself
    and for skipped settings).

    Attributes:
        count, ratio, sizes, ratio_k: the setting (:class:`~mspr_torch.studies.grid.StudySetting`).
        method: the method's name in the run.
        r100p, auc: R@100P and AUC (mean over seeds); ``*_lo``, ``*_hi``: their interval.
        p_r100p, p_auc: one-sided paired bootstrap p against the baseline;
            ``*_two_sided``: two-sided.
        n_queries: Q query frames. n_seeds: seeds averaged.
        r1: R@1. p_mcnemar_r1: McNemar's p against the baseline (single seed only).
        r100p_sd_seeds, auc_sd_seeds: standard deviation over seeds (NaN for one seed).
        status: ``"ok"`` or ``"n/a (reason)"``.
    """

    count: int
    ratio: float
    sizes: tuple[float, ...]
    method: str
    r100p: float = math.nan
    r100p_lo: float = math.nan
    r100p_hi: float = math.nan
    auc: float = math.nan
    auc_lo: float = math.nan
    auc_hi: float = math.nan
    p_r100p: float = math.nan
    p_auc: float = math.nan
    n_queries: int = 0
    ratio_k: int
    p_r100p_two_sided: float = math.nan
    p_auc_two_sided: float = math.nan
    r1: float = math.nan
    p_mcnemar_r1: float = math.nan
    n_seeds: int = 0
    r100p_sd_seeds: float = math.nan
    auc_sd_seeds: float = math.nan
    status: str

    @property
    def ok(self) -> bool:
        """The setting ran."""
        return self.status == "ok"

    def csv_row(self) -> list[str]:
        """Values in :data:`STUDY_COLUMNS` order; NaN as an empty cell, sizes as ``6;12;24``."""
        out = []
        for col in STUDY_COLUMNS:
            v = getattr(self, col)
            if col == "sizes":
                out.append(";".join(f"{s:g}" for s in v))
            elif isinstance(v, float):
                out.append("" if math.isnan(v) else repr(v))
            else:
                out.append(str(v))
        return out


#: Columns of ``study.csv``, in order.
STUDY_COLUMNS = tuple(f.name for f in fields(StudyRow))


def write_study_csv(path: str | Path, rows: Sequence[StudyRow]) -> Path:
    """Write ``study.csv`` (columns :data:`STUDY_COLUMNS`) atomically."""
    with atomic_open(path, "w") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(STUDY_COLUMNS)
        for row in rows:
            writer.writerow(row.csv_row())
    return Path(path)


def format_study_markdown(
    rows: Sequence[StudyRow],
    *,
    title: str,
    baseline: str,
    n_resamples: int,
    level: float = 0.95,
    pivot_method: str = "multi_scale",
    alpha: float = 0.05,
) -> str:
    """The study as markdown: count x ratio grids of ``pivot_method``, then every row.

    Args:
        rows: from :func:`aggregate_study`.
        title: heading (dataset, traverses, features).
        baseline: how the baseline is described, e.g. ``"single_scale, sizes [6]"``.
        n_resamples: B, for the legend.
        level: interval coverage, for the legend.
        pivot_method: the method shown in the grids.
        alpha: one-sided p below which a grid cell is starred.
    """
    pct = f"{100 * level:g} %"
    lines = [
        f"# {title}",
        "",
        (
            f"Point estimate [{pct} percentile bootstrap interval over query frames, "
            f"B = {n_resamples}]. p: paired bootstrap, one-sided, fraction of resamples where "
            f"the setting is not better than the baseline ({baseline}); `*` marks "
            f"p < {alpha:g}, `<1/B` means no such resample. Count-1 rows are the same run "
            "for every ratio."
        ),
        "",
    ]
    ks = sorted({r.ratio_k for r in rows})
    counts = sorted({r.count for r in rows})
    grid = {(r.count, r.ratio_k): r for r in rows if r.method == pivot_method}
    for metric, label in (("r100p", "R@100P"), ("auc", "AUC")):
        lines += [f"## {label}, {pivot_method}", ""]
        lines.append(
            "| scales | "
            + " | ".join(f"ratio 2^({k}/{RATIO_ROOT}) = {ratio_from_exponent(k):.3f}" for k in ks)
            + " |"
        )
        lines.append("|---:|" + "---:|" * len(ks))
        for c in counts:
            cells = []
            for k in ks:
                r = grid.get((c, k))
                if r is None:
                    cells.append("")
                elif not r.ok:
                    cells.append(r.status)
                else:
                    p = getattr(r, f"p_{metric}")
                    star = "*" if not math.isnan(p) and p < alpha else ""
                    sizes = ",".join(f"{s:g}" for s in r.sizes)
                    cells.append(
                        f"{_f(getattr(r, metric))}{star} [{_f(getattr(r, metric + '_lo'))}, "
                        f"{_f(getattr(r, metric + '_hi'))}] ({sizes})"
                    )
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## All settings and methods", ""]
    head = [
        "scales",
        "ratio",
        "sizes",
        "method",
        "R@100P",
        f"{pct} CI",
        "p",
        "AUC",
        f"{pct} CI",
        "p",
        "R@1",
        "p McNemar",
        "status",
    ]
    lines.append("| " + " | ".join(head) + " |")
    lines.append(
        "|"
        + "|".join("---:" if h not in ("sizes", "method", "status") else ":---" for h in head)
        + "|"
    )
    for r in rows:
        sizes = ",".join(f"{s:g}" for s in r.sizes)
        if not r.ok:
            cells = [str(r.count), f"{r.ratio:.3f}", sizes, r.method] + [""] * 8 + [r.status]
        else:
            cells = [
                str(r.count),
                f"{r.ratio:.3f}",
                sizes,
                r.method,
                _f(r.r100p),
                f"[{_f(r.r100p_lo)}, {_f(r.r100p_hi)}]",
                _p(r.p_r100p, n_resamples),
                _f(r.auc),
                f"[{_f(r.auc_lo)}, {_f(r.auc_hi)}]",
                _p(r.p_auc, n_resamples),
                _f(r.r1),
                _p(r.p_mcnemar_r1, None),
                "ok",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _f(v: float) -> str:
    return "-" if v is None or math.isnan(v) else f"{v:.3f}"


def _p(p: float, n_resamples: int | None) -> str:
    if math.isnan(p):
        return "-"
    if p == 0 and n_resamples:
        return "<1/B"
    return f"{p:.1e}" if 0 < p < 0.001 else f"{p:.3f}"
