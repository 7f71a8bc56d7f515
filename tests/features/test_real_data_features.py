"""Real data: single-frame place recognition on GardensPoint Walking, day_left -> day_right.

Reference day_left (200 frames), query day_right (200 frames, same route walked on
the other side of the path), frame-aligned, correct within +-2 frames. Features
-> PCA fitted on the reference only (90% variance) -> nearest reference by
Euclidean distance -> R@1. Floors sit a little below the values measured with
exactly these settings (torch 2.x CPU; the numbers are deterministic) and are
given next to each assertion.
"""

from __future__ import annotations

import re
import warnings

import cv2
import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mspr_torch.data import Route, list_images
from mspr_torch.features.extract import extract_features
from mspr_torch.features.pca import PCA
from mspr_torch.features.pixels import PixelsBackbone
from mspr_torch.paths import PROJECT_ROOT
from tests.conftest import DATA_ROOT, missing_data_failure, needs_extra, require_or_skip

TOLERANCE_FRAMES = 2
HALF = (480, 270)  # (W, H): day frames are 960x540, an exact factor 2
CNN_INPUT = (72, 128)  # small keeps the test fast; 224x224 from full frames: 0.88 (benchmarks/)


# Two EfficientNet passes over 400 frames (marked slow, still run in CI); the whole file
# takes ~14 s of CPU time (measured with `time pytest`, load-independent).
has_efficientnet = needs_extra("pretrained")


@pytest.fixture(scope="module")
def file_routes(gardens_point_dir) -> tuple[Route, Route]:
    return (
        Route("day_left", frames=list_images(gardens_point_dir / "day_left")),
        Route("day_right", frames=list_images(gardens_point_dir / "day_right")),
    )


@pytest.fixture(scope="module")
def half_routes(file_routes) -> tuple[Route, Route]:
    """The same frames decoded once and halved (INTER_AREA), shared by the backbones below."""

    def halve(route: Route) -> Route:
        frames = [
            cv2.resize(img, HALF, interpolation=cv2.INTER_AREA) for img in route.iter_images()
        ]
        return Route(route.name, frames=np.stack(frames))

    return halve(file_routes[0]), halve(file_routes[1])


def recall_at_1(ref_feats: torch.Tensor, query_feats: torch.Tensor) -> float:
    pca = PCA(variance_fraction=0.9).fit(ref_feats)
    dist = torch.cdist(pca(query_feats), pca(ref_feats))  # [Q,R]
    best = dist.argmin(dim=1)
    truth = torch.arange(len(query_feats))
    return ((best - truth).abs() <= TOLERANCE_FRAMES).float().mean().item()


def r1(routes, backbone) -> float:
    ref, query = routes
    kw = {"batch_size": 50, "num_workers": 2, "progress": False}
    return recall_at_1(
        extract_features(ref, backbone, **kw), extract_features(query, backbone, **kw)
    )


@pytest.fixture(scope="module")
def pixels_r1(file_routes) -> float:
    # end to end from the JPEG files (decode + INTER_AREA to 48x64)
    return r1(file_routes, PixelsBackbone(image_size=(48, 64)))


@pytest.fixture(scope="module")
def efficientnet_r1(half_routes) -> dict[bool, float]:
    from mspr_torch.features.convnet import EfficientNetLiteBackbone

    return {
        pre: r1(half_routes, EfficientNetLiteBackbone(pretrained=pre, input_size=CNN_INPUT))
        for pre in (True, False)
    }


def test_pixels_floor(pixels_r1):
    # measured 0.380 (raw 48x64 gray, PCA 59 components)
    assert pixels_r1 >= 0.33


def test_pixels_patch_normalised_floor(half_routes):
    # measured 0.365 (SeqSLAM's 32x64 with 8x8 patch normalisation, PCA 125 components)
    assert r1(half_routes, PixelsBackbone(image_size=(32, 64), patch_size=8)) >= 0.32


def test_gist_floor(half_routes):
    cfg = OmegaConf.load(PROJECT_ROOT / "conf" / "features" / "gist.yaml")
    # measured 0.545 with conf/features/gist.yaml (48x64, 512-D)
    assert r1(half_routes, instantiate(cfg.backbone)) >= 0.50


@pytest.mark.slow
@has_efficientnet
def test_efficientnet_floor_and_beats_pixels(efficientnet_r1, pixels_r1):
    # measured 0.810 at 72x128 (0.785 at 96x128; 0.88 at 224x224 from full frames); pixels 0.380
    assert efficientnet_r1[True] >= 0.75
    assert efficientnet_r1[True] >= pixels_r1 + 0.3


@pytest.mark.slow
@has_efficientnet
def test_pretrained_separates_places_far_better_than_random_init(efficientnet_r1):
    # measured: pretrained 0.810, the same architecture with random init (seed 0) 0.105
    assert efficientnet_r1[False] <= 0.3
    assert efficientnet_r1[True] >= efficientnet_r1[False] + 0.5


def test_torchvision_pretrained_resnet_beats_pixels(half_routes, pixels_r1):
    """Runs where the torchvision ImageNet weights are in the hub cache (no download here)."""
    import os

    import torchvision

    from mspr_torch.features.convnet import ConvNetBackbone

    url = torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url
    cached = os.path.join(torch.hub.get_dir(), "checkpoints", url.rsplit("/", 1)[-1])
    if not os.path.isfile(cached):
        pytest.skip(f"torchvision resnet18 weights not cached at {cached} (offline CI)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bb = ConvNetBackbone(
            arch="resnet18", layer="layer3", input_size=CNN_INPUT, weights_path=cached
        )
    assert r1(half_routes, bb) >= pixels_r1 + 0.2


# --- missing data: a skip here, a failure in CI -------------------------------------------


def test_missing_data_skips_and_fails_under_require_data(monkeypatch, tmp_path):
    missing = tmp_path / "no_such_dataset"
    named = re.escape(str(missing))
    monkeypatch.delenv("MSPR_REQUIRE_DATA", raising=False)
    with pytest.raises(pytest.skip.Exception, match=named):
        require_or_skip(missing, "a dataset")
    monkeypatch.setenv("MSPR_REQUIRE_DATA", "0")
    with pytest.raises(pytest.skip.Exception, match=named):
        require_or_skip(missing, "a dataset")
    monkeypatch.setenv("MSPR_REQUIRE_DATA", "1")
    with pytest.raises(pytest.fail.Exception, match=named + ".*MSPR_REQUIRE_DATA=1"):
        require_or_skip(missing, "a dataset")
    assert require_or_skip(tmp_path, "a dataset") == tmp_path


def test_other_skips_naming_a_data_folder_fail_under_require_data(monkeypatch):
    """The report hook's rule, for skips written without require_or_skip."""
    reason = f"real datasets missing under {DATA_ROOT}: ['corridor']"
    monkeypatch.delenv("MSPR_REQUIRE_DATA", raising=False)
    assert missing_data_failure(reason) is None
    monkeypatch.setenv("MSPR_REQUIRE_DATA", "1")
    assert str(DATA_ROOT) in missing_data_failure(reason)
    assert missing_data_failure("needs a CUDA device") is None
