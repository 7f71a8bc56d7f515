"""Place categorisation: the per-class split, the scores, the files, and a real two-class set."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hydra.utils import instantiate
from sklearn.metrics import confusion_matrix
from sklearn.svm import SVC

from mspr_torch.categorise import Categorisation, categorise, load_categories, run_categorisation
from mspr_torch.categorise.plots import plot_confusion_matrix
from mspr_torch.features.block_pca import BlockPCA
from mspr_torch.features.houp import HOUP
from mspr_torch.paths import PROJECT_ROOT
from tests.conftest import CORRIDOR_DIR, GARDENS_POINT_DIR, require_or_skip
from tests.helpers import compose_config


def image_folders(root: Path, counts: dict[str, int], seed: int = 0) -> Path:
    """``root/<class>/<i>.png`` small random images, one brightness per class."""
    rng = np.random.default_rng(seed)
    for c, (cls, n) in enumerate(counts.items()):
        (root / cls).mkdir(parents=True)
        for i in range(n):
            img = np.clip(rng.normal(60 + 80 * c, 30, (24, 32, 3)), 0, 255).astype(np.uint8)
            cv2.imwrite(str(root / cls / f"{i}.png"), img)
    return root


def test_split_draws_a_fixed_count_per_class_deterministically(tmp_path):
    root = image_folders(tmp_path / "set", {"b_street": 7, "a_office": 5, "c_park": 9})
    split = load_categories(data_dir=root, train_per_class=3, seed=4)
    assert split.train.classes == ("a_office", "b_street", "c_park")
    assert np.bincount(split.train.labels).tolist() == [3, 3, 3]
    assert np.bincount(split.test.labels).tolist() == [2, 4, 6]
    assert not set(split.train.files) & set(split.test.files)
    for files, labels in ((split.train.files, split.train.labels), (split.test.files, split.test.labels)):
        assert all(f.parent.name == split.train.classes[y] for f, y in zip(files, labels))
    again = load_categories(data_dir=root, train_per_class=3, seed=4)
    assert again.train.files == split.train.files
    other = load_categories(data_dir=root, train_per_class=3, seed=5)
    assert other.train.files != split.train.files


def test_bad_sets_and_callers_are_named(tmp_path):
    root = image_folders(tmp_path / "set", {"a": 4, "b": 9})
    with pytest.raises(ValueError, match=r"class 'a' has 4 images, but train_per_class=4"):
        load_categories(data_dir=root, train_per_class=4)
    with pytest.raises(ValueError, match="at least two"):
        load_categories(data_dir=image_folders(tmp_path / "one", {"only": 3}), train_per_class=1)
    with pytest.raises(ValueError, match="needs a data_dir"):
        load_categories(data_dir=None)
    # train.py composes dataset=categories (it is an option of its dataset group) and is refused
    cfg = compose_config("train", ["dataset=categories", f"dataset.data_dir={root}"], tmp_path / "out")
    with pytest.raises(Exception, match=r"train\.py cannot use it\. Run: python categorise\.py"):
        instantiate(cfg.dataset)
    cfg = compose_config("categorise", [f"dataset.data_dir={root}", "dataset.train_per_class=2"], tmp_path)
    assert len(instantiate(cfg.dataset).train) == 4


def test_scores_equal_scikit_learn():
    rng = np.random.default_rng(0)
    labels, predicted = rng.integers(0, 4, 50), rng.integers(0, 4, 50)
    labels[labels == 3] = 2  # class 3 has no test image
    result = Categorisation(("a", "b", "c", "d"), labels, predicted)
    ref = confusion_matrix(labels, predicted, labels=range(4))
    np.testing.assert_array_equal(result.confusion, ref)
    assert result.accuracy == pytest.approx(np.mean(labels == predicted))
    per = result.per_class_accuracy
    assert [per[k] for k in "abc"] == pytest.approx([ref[i, i] / ref[i].sum() for i in range(3)])
    assert np.isnan(per["d"])
    assert result.mean_per_class_accuracy == pytest.approx(np.mean([per[k] for k in "abc"]))


def test_categorise_checks_inputs_and_fits_the_classifier():
    x = np.array([[0.0, 0.0], [0.1, 0.0], [1.0, 1.0], [0.9, 1.0]])
    result = categorise(SVC(kernel="linear"), x, [0, 0, 1, 1], x[[1, 2]], [0, 1], ("a", "b"))
    assert result.predicted.tolist() == [0, 1] and result.accuracy == 1.0
    with pytest.raises(ValueError, match=r"classes without training images: \['b'\]"):
        categorise(SVC(kernel="linear"), x, [0, 0, 0, 0], x, [0, 0, 0, 0], ("a", "b"))
    with pytest.raises(ValueError, match="differ in size"):
        categorise(SVC(kernel="linear"), x, [0, 0, 1, 1], x[:, :1], [0, 0, 1, 1], ("a", "b"))


def test_confusion_plot_is_written(tmp_path):
    path = plot_confusion_matrix(np.array([[5, 1], [0, 7]]), ("indoor", "outdoor"), tmp_path / "c.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match=r"\(2, 2\) for 2 classes"):
        plot_confusion_matrix(np.eye(3), ("a", "b"), tmp_path / "d.png")


@pytest.fixture(scope="module")
def indoor_outdoor(tmp_path_factory) -> Path:
    """Corridor frames (indoor, 160 x 120) and GardensPoint day_left frames (outdoor
    campus), 50 each, linked into ``tmp/<class>/``."""
    corridor = require_or_skip(CORRIDOR_DIR, "Corridor")
    gardens = require_or_skip(GARDENS_POINT_DIR, "GardensPoint Walking")
    root = tmp_path_factory.mktemp("indoor_outdoor")
    sources = {"indoor": sorted((corridor / "ref").iterdir())[::2][:50],
               "outdoor": sorted((gardens / "day_left").iterdir())[::4][:50]}
    for cls, files in sources.items():
        (root / cls).mkdir()
        for f in files:
            os.symlink(f, root / cls / f.name)
    return root


@pytest.fixture(scope="module")
def feature_cache(tmp_path_factory) -> Path:
    """One feature cache for both real-data tests (same images, same HOUP settings)."""
    return tmp_path_factory.mktemp("feature_cache")


def test_houp_svm_tells_indoor_from_outdoor(indoor_outdoor, feature_cache, tmp_path):
    """20 training images per class, 30 test each; measured accuracy 1.0 (also with 5
    per class: the two sets differ in every respect); floor 0.95 allows a frame or two
    to go either way."""
    split = load_categories(data_dir=indoor_outdoor, train_per_class=20, seed=0)
    result = run_categorisation(split, HOUP(), BlockPCA(blocks=(3, 3), n_components=10),
                                SVC(kernel="linear"), tmp_path / "run", plots=False,
                                cache_dir=feature_cache)
    assert result.accuracy >= 0.95, result.accuracy
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["accuracy"] == result.accuracy and metrics["dataset"]["n_test"] == 60
    assert metrics["run"]["feature_dim"] == 90


def test_categorise_py_end_to_end(indoor_outdoor, feature_cache, tmp_path):
    out = tmp_path / "out"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    args = [sys.executable, "categorise.py", f"dataset.data_dir={indoor_outdoor}",
            f"paths.output_dir={out}", f"paths.cache_dir={feature_cache}",
            "dataset.train_per_class=20", "features.pca.n_components=12", "device=cpu"]
    proc = subprocess.run(args, cwd=PROJECT_ROOT, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    conf = json.loads((out / "confusion.json").read_text())
    assert metrics["dataset"]["classes"] == ["indoor", "outdoor"] and metrics["dataset"]["n_test"] == 60
    assert np.array(conf["counts"]).sum() == 60
    assert np.trace(conf["counts"]) / 60 == pytest.approx(metrics["accuracy"])
    rows = (out / "confusion.csv").read_text().splitlines()
    assert rows[0] == "true \\ predicted,indoor,outdoor" and len(rows) == 3
    assert len((out / "predictions.csv").read_text().splitlines()) == 61
    assert (out / "plots" / "confusion_matrix.png").stat().st_size > 1000
    assert set(metrics["per_class_accuracy"]) == {"indoor", "outdoor"}
