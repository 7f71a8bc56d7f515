"""Batched extraction and the on-disk feature cache."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
import torch

from mspr_torch.data import ImageDecodeError, Route
from mspr_torch.features.base import Backbone
from mspr_torch.features.extract import cache_key, cache_path, extract_features
from mspr_torch.features.pixels import PixelsBackbone


class CountingPixels(PixelsBackbone):
    """PixelsBackbone that counts forward calls and frames."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.calls = 0
        self.frames = 0

    def forward(self, images):
        self.calls += 1
        self.frames += images.shape[0]
        return super().forward(images)


def array_route(n=10, h=30, w=40, seed=0) -> Route:
    rng = np.random.default_rng(seed)
    return Route("toy route", frames=rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8))


def file_route(tmp_path, n=6) -> Route:
    rng = np.random.default_rng(1)
    paths = []
    for i in range(n):
        p = tmp_path / f"img{i}.png"
        cv2.imwrite(str(p), rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
        paths.append(p)
    return Route("files", frames=paths)


def plain_reference(route: Route, backbone: Backbone) -> torch.Tensor:
    rows = []
    for i in range(len(route)):
        img = backbone.prepare(route.image(i))
        x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
        rows.append(backbone(x)[0])
    return torch.stack(rows)


@pytest.mark.parametrize("batch_size,num_workers", [(1, 0), (4, 0), (3, 2), (64, 1)])
def test_equals_frame_by_frame(batch_size, num_workers):
    route = array_route()
    bb = PixelsBackbone(image_size=(12, 16), patch_size=4)
    feats = extract_features(
        route, bb, batch_size=batch_size, num_workers=num_workers, progress=False
    )
    assert feats.dtype == torch.float32 and feats.device.type == "cpu"
    assert tuple(feats.shape) == (10, 192)
    torch.testing.assert_close(feats, plain_reference(route, bb))


def test_file_route_and_decode_error_names_file(tmp_path):
    route = file_route(tmp_path)
    bb = PixelsBackbone(image_size=(12, 16))
    feats = extract_features(route, bb, batch_size=4, num_workers=2, progress=False)
    torch.testing.assert_close(feats, plain_reference(route, bb))
    (tmp_path / "img3.png").write_bytes(b"not an image")
    with pytest.raises(ImageDecodeError, match="img3.png"):
        extract_features(route, bb, batch_size=4, num_workers=2, progress=False)


def test_cache_reuses_without_calling_backbone(tmp_path):
    route = array_route()
    bb = CountingPixels(image_size=(12, 16))
    first = extract_features(route, bb, batch_size=4, cache_dir=tmp_path, progress=False)
    assert bb.calls == 3 and bb.frames == 10
    second = extract_features(route, bb, batch_size=4, cache_dir=tmp_path, progress=False)
    assert bb.calls == 3, "second call must come from the cache"
    torch.testing.assert_close(second, first, rtol=0, atol=0)
    assert len(list(tmp_path.iterdir())) == 1


def test_changed_config_or_route_rebuilds(tmp_path):
    route = array_route()
    a = CountingPixels(image_size=(12, 16))
    extract_features(route, a, cache_dir=tmp_path, progress=False)
    b = CountingPixels(image_size=(12, 16), patch_size=4)  # same out_dim, other config
    fb = extract_features(route, b, cache_dir=tmp_path, progress=False)
    assert b.calls == 1
    torch.testing.assert_close(fb, plain_reference(route, b))
    c = CountingPixels(image_size=(12, 16))
    extract_features(array_route(seed=5), c, cache_dir=tmp_path, progress=False)
    assert c.calls == 1, "other frame content must not hit the cache"
    assert len(list(tmp_path.glob("*.feat"))) == 3


@pytest.mark.parametrize("damage", ["truncate", "flip_byte", "garbage", "empty"])
def test_corrupt_cache_rebuilds_with_warning(tmp_path, caplog, damage):
    route = array_route()
    bb = CountingPixels(image_size=(12, 16))
    good = extract_features(route, bb, cache_dir=tmp_path, progress=False)
    key, _ = cache_key(route, bb)
    path = cache_path(tmp_path, route, bb, key)
    raw = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(raw[: len(raw) - 100])
    elif damage == "flip_byte":
        path.write_bytes(raw[:-5] + bytes([raw[-5] ^ 0xFF]) + raw[-4:])
    elif damage == "garbage":
        path.write_bytes(b"\x00" * 64)
    else:
        path.write_bytes(b"")
    with caplog.at_level(logging.WARNING, logger="mspr_torch.features.extract"):
        again = extract_features(route, bb, cache_dir=tmp_path, progress=False)
    assert bb.calls == 2, "a damaged cache must be rebuilt"
    assert any("rebuilding feature cache" in r.message for r in caplog.records)
    torch.testing.assert_close(again, good, rtol=0, atol=0)
    # the rebuilt file is valid again
    extract_features(route, bb, cache_dir=tmp_path, progress=False)
    assert bb.calls == 2


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    import os

    route = array_route()
    bb = PixelsBackbone(image_size=(12, 16))

    def crash(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk full"):
        extract_features(route, bb, cache_dir=tmp_path, progress=False)
    assert list(tmp_path.iterdir()) == [], "no final file and no temp file after a failed write"
    monkeypatch.undo()
    extract_features(route, bb, cache_dir=tmp_path, progress=False)
    assert [p.suffix for p in tmp_path.iterdir()] == [".feat"]


def test_wrong_backbone_output_shape_is_named():
    class Bad(PixelsBackbone):
        def forward(self, images):
            return super().forward(images)[:, :5]

    with pytest.raises(ValueError, match="out_dim=192"):
        extract_features(array_route(), Bad(image_size=(12, 16)), progress=False)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_equals_cpu():
    route = array_route()
    bb = PixelsBackbone(image_size=(12, 16), patch_size=4)
    cpu = extract_features(route, bb, progress=False)
    gpu = extract_features(route, bb, device="cuda", progress=False)
    assert gpu.device.type == "cpu"
    torch.testing.assert_close(gpu, cpu, rtol=1e-5, atol=1e-5)
