"""Train a classifier on training features, score it on test features: accuracy and confusion.

Fazl-Ersi & Tsotsos (IJRR 2012) categorise places with a linear SVM (LIBSVM, linear
kernel) on HOUP descriptors scaled to [0, 1]. Any scikit-learn style classifier with
``fit(x, y)`` and ``predict(x)`` works here; ``conf/categorise.yaml`` builds
``sklearn.svm.SVC(kernel="linear")``, scikit-learn's wrapper of LIBSVM.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Categorisation:
    """Test-set outcome.

    Attributes:
        classes: C class names.
        labels: (N,) true classes of the test images. predicted: (N,) predicted classes.
        confusion: (C, C) int64 counts, row = true class, column = predicted class.
    """

    classes: tuple[str, ...]
    labels: np.ndarray
    predicted: np.ndarray

    @property
    def confusion(self) -> np.ndarray:
        c = len(self.classes)
        flat = np.bincount(self.labels * c + self.predicted, minlength=c * c)
        return flat.reshape(c, c)

    @property
    def accuracy(self) -> float:
        """Fraction of test images classified correctly."""
        return float(np.mean(self.labels == self.predicted))

    @property
    def per_class_accuracy(self) -> dict[str, float]:
        """Per class, the fraction of its test images classified correctly (NaN: none)."""
        conf = self.confusion
        total = conf.sum(axis=1)
        return {
            cls: float(conf[i, i] / total[i]) if total[i] else float("nan")
            for i, cls in enumerate(self.classes)
        }

    @property
    def mean_per_class_accuracy(self) -> float:
        """Mean of the per-class accuracies (the scene-set convention), classes with tests."""
        values = [v for v in self.per_class_accuracy.values() if not np.isnan(v)]
        return float(np.mean(values))


def categorise(
    classifier: Any,
    train_feats: np.ndarray,
    train_labels: np.ndarray,
    test_feats: np.ndarray,
    test_labels: np.ndarray,
    classes: tuple[str, ...],
) -> Categorisation:
    """Fit ``classifier`` on the training features and predict the test images.

    Args:
        classifier: an unfitted scikit-learn style classifier (``fit``, ``predict``).
        train_feats: (N, P) training features. train_labels: (N,) int class indices.
        test_feats: (M, P) test features. test_labels: (M,) int class indices.
        classes: C class names, index = label.

    Returns:
        The :class:`Categorisation` of the test images.

    Raises:
        ValueError: shapes that do not agree, labels outside [0, C), or a class without
            training images.
    """
    train_feats, test_feats = np.asarray(train_feats), np.asarray(test_feats)
    train_labels = np.asarray(train_labels, dtype=np.int64)
    test_labels = np.asarray(test_labels, dtype=np.int64)
    parts = (("train", train_feats, train_labels), ("test", test_feats, test_labels))
    for what, feats, labels in parts:
        if feats.ndim != 2 or labels.shape != (feats.shape[0],):
            raise ValueError(
                f"{what} features must be (N, P) with (N,) labels, got {feats.shape} and {labels.shape}"
            )
        if labels.size and (labels.min() < 0 or labels.max() >= len(classes)):
            raise ValueError(
                f"{what} labels must lie in [0, {len(classes)}), got {labels.min()}..{labels.max()}"
            )
    if train_feats.shape[1] != test_feats.shape[1]:
        raise ValueError(
            f"train and test features differ in size: {train_feats.shape[1]} and {test_feats.shape[1]}"
        )
    missing = sorted(set(range(len(classes))) - set(train_labels.tolist()))
    if missing:
        raise ValueError(f"classes without training images: {[classes[i] for i in missing]}")
    classifier.fit(train_feats, train_labels)
    predicted = np.asarray(classifier.predict(test_feats), dtype=np.int64)
    return Categorisation(tuple(classes), test_labels, predicted)
