"""Condition augmentation: determinism, identity at strength 0, what each change does,
the apply probability, validation, and augmented routes through feature extraction."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mspr_torch.data import Route
from mspr_torch.data.augment import AugmentedRoute, ConditionAugment, augmented_views
from mspr_torch.features.extract import extract_features
from mspr_torch.features.pixels import PixelsBackbone

#: Every range at its identity value: nothing changes unless a test turns it on.
IDENTITY = dict(
    probability=1.0,
    gamma=(1.0, 1.0),
    brightness=(0.0, 0.0),
    contrast=(1.0, 1.0),
    blur_sigma=(0.0, 0.0),
    noise_std=(0.0, 0.0),
    low_light=(1.0, 1.0),
    desaturate=(0.0, 0.0),
    haze=(0.0, 0.0),
    shift=0.0,
    crop=(1.0, 1.0),
)


def only(**changes) -> ConditionAugment:
    """An augmentation that applies just ``changes`` (probability 1)."""
    return ConditionAugment(**{**IDENTITY, **changes})


def texture(h: int = 48, w: int = 64, seed: int = 0) -> np.ndarray:
    """(h, w, 3) uint8 uniform random pixels."""
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def grey(level: int = 128, h: int = 16, w: int = 16) -> np.ndarray:
    return np.full((h, w, 3), level, dtype=np.uint8)


def small_route() -> Route:
    frames = np.random.default_rng(0).integers(0, 256, (5, 32, 64, 3), dtype=np.uint8)
    return Route(name="r", frames=frames)


# ---------------------------------------------------------------- determinism, identity


def test_same_view_and_frame_give_the_same_image():
    aug, img = ConditionAugment(probability=1.0), texture()
    assert np.array_equal(aug(img, 1, 7), aug(img, 1, 7))
    assert np.array_equal(ConditionAugment(probability=1.0)(img, 1, 7), aug(img, 1, 7))


def test_other_views_frames_or_seeds_give_other_images():
    aug, img = ConditionAugment(probability=1.0), texture()
    base = aug(img, 0, 3)
    assert not np.array_equal(base, aug(img, 1, 3))
    assert not np.array_equal(base, aug(img, 0, 4))
    assert not np.array_equal(base, ConditionAugment(probability=1.0, seed=1)(img, 0, 3))


@pytest.mark.parametrize("shape", [(31, 47), (1, 1), (480, 640)])
def test_strength_zero_returns_the_input_exactly(shape):
    img = texture(*shape)
    out = ConditionAugment(strength=0.0, probability=1.0)(img, 1, 5)
    assert out.dtype == np.uint8 and np.array_equal(out, img)


@pytest.mark.parametrize("shape", [(31, 47), (1, 7), (480, 640)])
def test_shape_and_dtype_are_kept(shape):
    img = texture(*shape)
    out = ConditionAugment(probability=1.0)(img, 0, 2)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert not np.array_equal(out, img)


def test_input_is_not_modified():
    img = texture()
    before = img.copy()
    ConditionAugment(probability=1.0)(img, 0, 0)
    assert np.array_equal(img, before)


def test_half_strength_gives_a_smaller_change_than_full():
    img = texture()
    diff = {
        s: np.abs(only(contrast=(0.3, 0.3), strength=s)(img, 0, 0).astype(int) - img).mean()
        for s in (0.5, 1.0)
    }
    assert 0 < diff[0.5] < diff[1.0]


def test_strength_moves_every_range_toward_identity():
    aug = only(strength=0.5, gamma=(0.25, 4.0), shift=0.2, crop=(0.6, 1.0))
    draws = [aug.draw(0, i) for i in range(300)]
    gammas = np.array([d.gamma for d in draws])
    # In log space: 0.25..4 at half strength is 0.5..2, still symmetric about 1.
    assert gammas.min() >= 0.5 and gammas.max() <= 2.0 and gammas.max() > 1.8
    assert abs(np.mean(gammas < 1.0) - 0.5) < 0.1
    shifts = np.array([d.shift_x for d in draws])
    assert np.abs(shifts).max() <= 0.1 and np.abs(shifts).max() > 0.09
    assert min(d.crop_scale for d in draws) >= 0.8


def test_changing_one_range_does_not_reshuffle_the_other_draws():
    a = ConditionAugment(probability=0.5).draw(1, 9)
    b = ConditionAugment(probability=0.5, gamma=(0.8, 1.2), haze=(0.1, 0.2)).draw(1, 9)
    assert (a.crop_scale, a.shift_x, a.shift_y, a.contrast, a.blur_sigma, a.noise_seed) == (
        b.crop_scale,
        b.shift_x,
        b.shift_y,
        b.contrast,
        b.blur_sigma,
        b.noise_seed,
    )
    assert (a.gamma == 1.0) == (b.gamma == 1.0)  # same coin
    assert (a.haze == 0.0) == (b.haze == 0.0)


# ---------------------------------------------------------------- each change


def test_gamma_above_one_darkens_mid_grey():
    out = only(gamma=(2.0, 2.0))(grey(128), 0, 0)
    assert np.all(out == round(255 * (128 / 255) ** 2))  # 64


def test_gamma_is_drawn_log_uniformly():
    gammas = np.array([only(gamma=(0.5, 2.0)).draw(0, i).gamma for i in range(400)])
    assert gammas.min() >= 0.5 and gammas.max() <= 2.0
    assert abs(np.mean(gammas < 1.0) - 0.5) < 0.08  # linear drawing would give 1/3


def test_brightness_adds_a_fraction_of_full_range():
    out = only(brightness=(0.2, 0.2))(grey(100), 0, 0)
    assert np.all(out == 100 + 51)


def test_contrast_scales_about_the_mean():
    img = texture() // 2  # mean ~64, so scaling about mid-grey would show
    out = only(contrast=(0.5, 0.5))(img, 0, 0).astype(float)
    assert abs(out.mean() - img.mean()) < 1.0
    assert out.std() == pytest.approx(img.std() / 2, rel=0.02)


def test_haze_raises_the_mean_and_lowers_the_spread():
    img = texture() // 2  # dark texture, below the overlay
    out = only(haze=(0.5, 0.5))(img, 0, 0).astype(float)
    assert out.mean() > img.mean() + 40
    assert out.std() < 0.6 * img.std()


def test_low_light_lowers_the_mean_a_lot():
    img, aug = texture(), only(low_light=(0.2, 0.2))
    frame = next(i for i in range(100) if aug.draw(0, i).low_light != 1.0)  # chance 1/2
    out = aug(img, 0, frame).astype(float)
    assert out.mean() < 0.3 * img.mean()
    assert not np.array_equal(out, np.rint(img * 0.2))  # noise was added


def test_low_light_follows_half_the_probability():
    aug = only(low_light=(0.2, 0.2), probability=0.6)
    share = np.mean([aug.draw(0, i).low_light != 1.0 for i in range(1000)])
    assert abs(share - 0.3) < 0.05


def test_full_desaturation_gives_grey():
    out = only(desaturate=(1.0, 1.0))(texture(), 0, 0).astype(int)
    assert np.abs(out[..., 0] - out[..., 1]).max() <= 1
    assert np.abs(out[..., 1] - out[..., 2]).max() <= 1
    assert out.std() > 10  # grey, not flat


def test_blur_smooths_a_random_texture():
    img = texture()
    out = only(blur_sigma=(1.5, 1.5))(img, 0, 0)

    def roughness(x: np.ndarray) -> float:
        return float(np.abs(np.diff(x.astype(float), axis=1)).mean())

    assert roughness(out) < 0.5 * roughness(img)


def test_blur_scales_with_image_width():
    rough = []
    for w in (64, 256):
        img = texture(16, w)
        out = only(blur_sigma=(1.0, 1.0))(img, 0, 0).astype(float)
        rough.append(np.abs(np.diff(out, axis=1)).mean())
    assert rough[1] < 0.6 * rough[0]  # 4x the width, 4x the sigma in pixels


def test_noise_has_the_drawn_standard_deviation():
    out = only(noise_std=(0.04, 0.04))(grey(128, 64, 64), 0, 0).astype(float)
    assert out.std() == pytest.approx(0.04 * 255, rel=0.1)
    assert abs(out.mean() - 128) < 0.5


def _centroid(img: np.ndarray) -> np.ndarray:
    """(x, y) centre of mass of the brightness."""
    g = img.astype(float).sum(axis=2)
    ys, xs = np.indices(g.shape)
    return np.array([(xs * g).sum(), (ys * g).sum()]) / g.sum()


def test_shift_moves_a_bright_square_by_the_drawn_pixels():
    h, w = 48, 64
    img = np.zeros((h, w, 3), np.uint8)
    img[19:29, 27:37] = 255
    aug = only(shift=0.15, probability=0.0)
    moved = []
    for frame in range(6):
        p = aug.draw(0, frame)
        step = _centroid(aug(img, 0, frame)) - _centroid(img)
        assert step == pytest.approx([p.shift_x * w, p.shift_y * h], abs=0.3)
        assert np.all(np.abs(step) <= [0.15 * w + 0.3, 0.15 * h + 0.3])
        moved.append(step)
    assert np.abs(moved).max() > 3  # the shifts are not all tiny


def test_crop_zooms_into_the_drawn_window():
    h, w = 24, 64
    img = np.repeat((40 + 2 * np.arange(w, dtype=np.uint8))[None, :, None], h, axis=0)
    img = np.repeat(img, 3, axis=2)  # horizontal ramp, 2 levels per pixel
    aug = only(crop=(0.5, 0.5))
    for frame in range(3):
        x0 = aug.draw(0, frame).crop_x * 0.5 * w
        out = aug(img, 0, frame)[h // 2, 1:-1, 0].astype(float)
        # Output column j shows input column x0 + (j + 0.5) / 2 - 0.5: the ramp at half slope.
        j = np.arange(1, w - 1)
        assert out == pytest.approx(40 + 2 * (x0 + (j + 0.5) / 2 - 0.5), abs=0.6)


def test_probability_is_the_share_of_frames_with_gamma():
    aug = only(gamma=(2.0, 2.0), probability=0.3)
    img = grey(128, 2, 2)
    share = np.mean([not np.array_equal(aug(img, 0, i), img) for i in range(1000)])
    assert abs(share - 0.3) < 0.05


# ---------------------------------------------------------------- settings


@pytest.mark.parametrize(
    "field, value",
    [
        ("views", 0),
        ("views", 1.5),
        ("seed", -1),
        ("strength", 1.5),
        ("probability", -0.1),
        ("gamma", (2.0, 0.5)),
        ("gamma", (0.0, 1.0)),
        ("brightness", (0.5, -0.5)),
        ("contrast", (-0.5, 1.0)),
        ("blur_sigma", (-1.0, 1.0)),
        ("noise_std", (0.0,)),
        ("low_light", (0.0, 0.5)),
        ("low_light", (0.5, 1.5)),
        ("desaturate", (0.0, 1.2)),
        ("haze", (-0.1, 0.5)),
        ("shift", 0.5),
        ("shift", -0.1),
        ("crop", (0.0, 1.0)),
        ("crop", "ab"),
    ],
)
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=rf"ConditionAugment\.{field} .*got"):
        ConditionAugment(**{field: value})


def test_ranges_accept_lists_and_list_configs():
    omegaconf = pytest.importorskip("omegaconf")
    aug = ConditionAugment(gamma=[0.8, 1.25], crop=omegaconf.OmegaConf.create([0.9, 1]))
    assert aug.gamma == (0.8, 1.25) and aug.crop == (0.9, 1.0)
    assert all(type(v) is float for v in aug.crop)


def test_config_is_json_and_rebuilds_the_same_augmentation():
    aug = ConditionAugment(views=3, seed=4, gamma=[0.7, 1.4])
    cfg = json.loads(json.dumps(aug.config()))
    assert ConditionAugment(**{k: v for k, v in cfg.items() if k != "version"}) == aug
    assert cfg != ConditionAugment(views=3, seed=5, gamma=[0.7, 1.4]).config()


def test_bad_view_frame_or_image_raise():
    aug = ConditionAugment(views=2)
    with pytest.raises(ValueError, match="view"):
        aug(texture(), 2, 0)
    with pytest.raises(ValueError, match="frame"):
        aug(texture(), 0, -1)
    with pytest.raises(ValueError, match="uint8"):
        aug(texture().astype(np.float32), 0, 0)


# ---------------------------------------------------------------- augmented routes


def test_augmented_route_is_a_lazy_view_of_the_route():
    route, aug = small_route(), ConditionAugment(views=3, probability=1.0)
    view = AugmentedRoute(route, aug, 2)
    assert view.name == "r~aug2" and len(view) == 5
    assert not view.is_files and view.positions_m is None and view.odometry_m is None
    for i in (0, 4):
        assert np.array_equal(view.image(i), aug(route.image(i), 2, i))
    assert all(np.array_equal(a, view.image(i)) for i, a in enumerate(view.iter_images()))
    assert [v.name for v in augmented_views(route, aug)] == ["r~aug0", "r~aug1", "r~aug2"]


def test_augmented_route_passes_metric_information_through():
    frames = np.zeros((3, 4, 4, 3), np.uint8)
    pos = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]])
    route = Route(name="m", frames=frames, positions_m=pos, timestamps_s=[0.0, 1.0, 2.0])
    view = AugmentedRoute(route, ConditionAugment(), 0)
    assert np.array_equal(view.positions_m, pos)
    assert np.array_equal(view.timestamps_s, [0.0, 1.0, 2.0])
    assert np.allclose(view.distance_along_m(), [0.0, 5.0, 6.0])


def test_augmented_route_fingerprint():
    route, aug = small_route(), ConditionAugment(views=2)
    fp = AugmentedRoute(route, aug, 0).fingerprint()
    assert fp == AugmentedRoute(route, ConditionAugment(views=2), 0).fingerprint()
    assert fp != AugmentedRoute(route, aug, 1).fingerprint()
    assert fp != AugmentedRoute(route, ConditionAugment(views=2, seed=1), 0).fingerprint()
    assert fp != AugmentedRoute(route, ConditionAugment(views=2, haze=(0, 0.2)), 0).fingerprint()
    assert fp != route.fingerprint()
    other = Route(name="r", frames=route.frames[::-1].copy())
    assert fp != AugmentedRoute(other, aug, 0).fingerprint()


@pytest.mark.parametrize("view", [-1, 2, 1.0])
def test_augmented_route_rejects_a_bad_view(view):
    with pytest.raises(ValueError, match="view"):
        AugmentedRoute(small_route(), ConditionAugment(views=2), view)


def test_features_of_an_augmented_route_are_cached_apart(tmp_path):
    route, aug = small_route(), ConditionAugment(views=2, probability=1.0)
    backbone = PixelsBackbone(image_size=(8, 16))
    base = extract_features(route, backbone, cache_dir=tmp_path, progress=False)
    views = [
        extract_features(v, backbone, cache_dir=tmp_path, progress=False)
        for v in augmented_views(route, aug)
    ]
    files = sorted(tmp_path.glob("*.feat"))
    assert len(files) == 3
    assert len({f.read_bytes() for f in files}) == 3
    assert views[0].shape == base.shape == (5, 8 * 16)
    assert not torch.equal(views[0], base) and not torch.equal(views[0], views[1])
    # A second call reads the cache and gives the same features.
    view0 = AugmentedRoute(route, aug, 0)
    again = extract_features(view0, backbone, cache_dir=tmp_path, progress=False)
    assert torch.equal(again, views[0])
    assert len(list(tmp_path.glob("*.feat"))) == 3
