"""The confusion-matrix figure of a categorisation run (matplotlib, only when drawn).

Drawn on the Agg canvas without pyplot and saved atomically, as
:mod:`mspr_torch.eval.plots` draws its figures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mspr_torch.files import atomic_open


def plot_confusion_matrix(
    confusion: np.ndarray, classes: tuple[str, ...], path: str | Path, title: str = "Confusion matrix",
    *, dpi: int = 120,
) -> Path:
    """Row-normalised confusion matrix, true class down, predicted across, counts written in.

    Args:
        confusion: (C, C) counts, row = true class.
        classes: C class names.
        path: destination PNG.
        title: figure title.
        dpi: resolution.

    Returns:
        ``path``.
    """
    confusion = np.asarray(confusion)
    c = len(classes)
    if confusion.shape != (c, c):
        raise ValueError(f"confusion must be ({c}, {c}) for {c} classes, got {confusion.shape}")
    rows = confusion.sum(axis=1, keepdims=True)
    share = np.divide(confusion, rows, out=np.zeros(confusion.shape), where=rows > 0)
    side = 2.5 + 0.45 * c
    fig = Figure(figsize=(side + 1.2, side))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    im = ax.imshow(share, cmap="Blues", vmin=0, vmax=1, interpolation="nearest")
    fig.colorbar(im, ax=ax, label="fraction of the true class", fraction=0.046, pad=0.04)
    for i in range(c):
        for j in range(c):
            if confusion[i, j]:
                ax.text(j, i, str(int(confusion[i, j])), ha="center", va="center", fontsize=8,
                        color="white" if share[i, j] > 0.5 else "black")
    ax.set(xticks=range(c), yticks=range(c), xlabel="predicted class", ylabel="true class",
           title=f"{title}\naccuracy {np.trace(confusion) / max(confusion.sum(), 1):.3f}")
    ax.set_xticklabels(classes, rotation=45, ha="right", fontsize=8)
    ax.set_yticklabels(classes, fontsize=8)
    fig.tight_layout()
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=dpi)
    return Path(path)
