"""Labelled image sets for place categorisation: a folder per class, split per class.

The scene-categorisation protocol of Fazl-Ersi & Tsotsos (IJRR 2012) and the scene sets
they use (e.g. 15-Scenes): a fixed number of training images per class drawn at random
(100 by default), every other image of the class for testing. The folder layout is
torchvision's ``ImageFolder``: ``data_dir/<class>/<image>``, classes in sorted order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mspr_torch.data.images import IMAGE_SUFFIXES, list_images
from mspr_torch.data.route import Route

#: The only ``caller`` that may load a categorisation set (``task_name`` of categorise.py).
CATEGORISE_TASK = "categorise"


@dataclass(frozen=True)
class LabelledImages:
    """Image files with a class each.

    Attributes:
        files: N image paths.
        labels: (N,) int64 class indices into ``classes``.
        classes: class names (folder names), index = label.
    """

    files: tuple[Path, ...]
    labels: np.ndarray
    classes: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.files)

    def route(self, name: str) -> Route:
        """The images as a :class:`Route` (for cached feature extraction)."""
        return Route(name=name, frames=list(self.files))


@dataclass(frozen=True)
class CategorySplit:
    """Training and test images of a categorisation set.

    Attributes:
        name: dataset name. train, test: the two parts (same ``classes``).
        train_per_class: training images drawn per class. seed: the draw's seed.
    """

    name: str
    train: LabelledImages
    test: LabelledImages
    train_per_class: int
    seed: int


def load_categories(
    *,
    data_dir: str | Path | None,
    train_per_class: int = 100,
    seed: int = 0,
    name: str = "categories",
    caller: str = CATEGORISE_TASK,
) -> CategorySplit:
    """Read ``data_dir/<class>/*`` and split every class into training and test images.

    Each class's files (natural order) are shuffled by a generator seeded with
    ``seed``; the first ``train_per_class`` train, the rest test.

    Args:
        data_dir: one sub-folder of images per class.
        train_per_class: training images per class (>= 1); each class needs more.
        seed: seed of the per-class draw.
        name: dataset name for reports.
        caller: the entry point's ``task_name``; only ``categorise`` loads such a set
            (train.py and eval.py match route pairs and are refused here).

    Returns:
        The split.

    Raises:
        ValueError: another caller; no data_dir; a bad ``train_per_class``; fewer than two
            classes; a class with no more than ``train_per_class`` images (named).
        FileNotFoundError: ``data_dir`` is missing or a class folder holds no image.
    """
    if caller != CATEGORISE_TASK:
        raise ValueError(
            f"dataset={name} is a place categorisation set (a folder of images per class), not a "
            f"route pair; {caller}.py cannot use it. Run: python categorise.py "
            f"dataset.data_dir=/path/to/classes"
        )
    if data_dir is None or str(data_dir).strip() in ("", "???"):
        raise ValueError(f"dataset {name!r} needs a data_dir: pass dataset.data_dir=/path/to/classes")
    root = Path(data_dir).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"dataset {name!r}: data_dir {root} does not exist")
    if int(train_per_class) != train_per_class or train_per_class < 1:
        raise ValueError(f"train_per_class must be a positive int, got {train_per_class}")
    classes = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if len(classes) < 2:
        raise ValueError(
            f"dataset {name!r}: {root} holds {len(classes)} class folder(s) {classes}; expected at "
            f"least two sub-folders of images ({', '.join(IMAGE_SUFFIXES)})"
        )
    rng = np.random.default_rng(int(seed))
    parts: dict[str, tuple[list[Path], list[int]]] = {"train": ([], []), "test": ([], [])}
    for label, cls in enumerate(classes):
        files = list_images(root / cls)
        if len(files) <= train_per_class:
            raise ValueError(
                f"dataset {name!r}: class {cls!r} has {len(files)} images, but train_per_class="
                f"{train_per_class} leaves none to test; use dataset.train_per_class="
                f"{max(1, len(files) - 1)} or fewer"
            )
        order = rng.permutation(len(files))
        for part, idx in (("train", order[:train_per_class]), ("test", order[train_per_class:])):
            parts[part][0].extend(files[i] for i in sorted(idx))
            parts[part][1].extend([label] * len(idx))
    made = {
        part: LabelledImages(tuple(files), np.asarray(labels, dtype=np.int64), tuple(classes))
        for part, (files, labels) in parts.items()
    }
    return CategorySplit(name, made["train"], made["test"], int(train_per_class), int(seed))
