"""Place categorisation end to end: features of both parts, reduction fitted on the
training part, classifier, report and figure.

HOUP's categorisation pipeline (Fazl-Ersi & Tsotsos, IJRR 2012): descriptors of every
image, per-block PCA and [0, 1] scaling fitted on the training images, a linear SVM.
The objects come ready-made (``categorise.py`` builds them from ``conf/``), so this
runs from a notebook too.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from mspr_torch.categorise.classify import Categorisation, categorise
from mspr_torch.categorise.data import CategorySplit
from mspr_torch.categorise.report import write_report
from mspr_torch.features.base import Backbone
from mspr_torch.features.extract import extract_features
from mspr_torch.features.pca import PCA

log = logging.getLogger(__name__)


def run_categorisation(
    split: CategorySplit,
    backbone: Backbone,
    reduction: PCA,
    classifier: Any,
    out: str | Path,
    *,
    device: str | torch.device = "cpu",
    batch_size: int = 64,
    cache_dir: str | Path | None = None,
    plots: bool = True,
    run: dict | None = None,
) -> Categorisation:
    """Categorise the test images of ``split`` and write the run's files to ``out``.

    Args:
        split: training and test images.
        backbone: feature extractor (e.g. :class:`~mspr_torch.features.houp.HOUP`).
        reduction: an unfitted PCA-like module, fitted here on the training features
            only (e.g. :class:`~mspr_torch.features.block_pca.BlockPCA`).
        classifier: unfitted scikit-learn style classifier.
        out: run directory (``metrics.json``, ``confusion.json``/``.csv``,
            ``predictions.csv``, ``plots/confusion_matrix.png``).
        device: where the backbone runs. batch_size: frames per forward pass.
        cache_dir: feature cache folder, or None.
        plots: draw the confusion matrix.
        run: extra JSON-able description stored under ``metrics.json["run"]``.

    Returns:
        The test-set outcome.
    """
    kwargs = {"batch_size": batch_size, "device": device, "cache_dir": cache_dir, "progress": False}
    train_raw = extract_features(split.train.route(f"{split.name}-train"), backbone, **kwargs)
    test_raw = extract_features(split.test.route(f"{split.name}-test"), backbone, **kwargs)
    reduction = reduction.fit(train_raw.double())
    with torch.no_grad():
        train_feats = reduction(train_raw.double()).numpy()
        test_feats = reduction(test_raw.double()).numpy()
    log.info("%d training, %d test images; %d -> %d features",
             len(split.train), len(split.test), backbone.out_dim, train_feats.shape[1])
    result = categorise(classifier, train_feats, split.train.labels, test_feats, split.test.labels,
                        split.train.classes)
    info = {"backbone_dim": int(backbone.out_dim), "feature_dim": int(train_feats.shape[1]),
            "classifier": repr(classifier), **(run or {})}
    write_report(result, split, out, info)
    if plots:
        from mspr_torch.categorise.plots import plot_confusion_matrix  # matplotlib only when drawn

        title = f"{split.name}: {type(backbone).__name__}, {type(classifier).__name__}"
        plot_confusion_matrix(result.confusion, result.classes,
                              Path(out) / "plots" / "confusion_matrix.png", title=title)
    log.info("accuracy %.3f, mean per-class accuracy %.3f",
             result.accuracy, result.mean_per_class_accuracy)
    return result
