"""Files of a categorisation run: metrics, confusion matrix (JSON and CSV), predictions.

Every file is written atomically (:mod:`mspr_torch.files`).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from mspr_torch.categorise.classify import Categorisation
from mspr_torch.categorise.data import CategorySplit
from mspr_torch.files import atomic_open, atomic_write_json


def write_report(
    result: Categorisation, split: CategorySplit, out: str | Path, run: dict
) -> dict[str, Path]:
    """Write ``metrics.json``, ``confusion.json``, ``confusion.csv`` and ``predictions.csv``.

    Args:
        result: the test-set outcome. split: the data it came from (files, protocol).
        out: run directory. run: what produced it (features, classifier, seed...).

    Returns:
        Name -> path of each file written.
    """
    out = Path(out)
    per_class = result.per_class_accuracy
    counts = {cls: int(n) for cls, n in zip(result.classes, result.confusion.sum(axis=1))}
    metrics = {
        "dataset": {
            "name": split.name,
            "classes": list(result.classes),
            "train_per_class": split.train_per_class,
            "seed": split.seed,
            "n_train": len(split.train),
            "n_test": len(split.test),
        },
        "accuracy": result.accuracy,
        "mean_per_class_accuracy": result.mean_per_class_accuracy,
        "per_class_accuracy": {k: (None if math.isnan(v) else v) for k, v in per_class.items()},
        "test_images_per_class": counts,
        "run": run,
    }
    names = ("metrics.json", "confusion.json", "confusion.csv", "predictions.csv")
    paths = {name: out / name for name in names}
    atomic_write_json(paths["metrics.json"], metrics)
    atomic_write_json(paths["confusion.json"], {
        "classes": list(result.classes),
        "rows": "true class",
        "columns": "predicted class",
        "counts": result.confusion.tolist(),
    })
    _write_csv(paths["confusion.csv"], ["true \\ predicted", *result.classes],
               [[cls, *map(int, row)] for cls, row in zip(result.classes, result.confusion)])
    _write_csv(paths["predictions.csv"], ["file", "true", "predicted", "correct"],
               [[str(f), result.classes[t], result.classes[p], int(t == p)]
                for f, t, p in zip(split.test.files, result.labels, result.predicted)])
    return paths


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    with atomic_open(path, "w") as f:
        f.write(buf.getvalue())
