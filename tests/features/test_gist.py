"""Gist against LabelMe ``LMgist`` reference outputs, plus checks derivable by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from mspr_torch.features import gist as gist_module
from mspr_torch.features.base import rgb_to_gray
from mspr_torch.features.gist import (
    Gist,
    block_edges,
    create_gabor,
    gist_gabor,
    prefilter,
    prefilter_circulant,
    prefilter_kernel,
    resize_crop,
    stretch,
    symmetric_indices,
)
from tests.conftest import GIST_REF_DIR, require_or_skip

CONSTANT_ROW = 6  # "const128" in labels.json


def _rand(*shape: int, dtype: torch.dtype = torch.float32, seed: int = 0) -> torch.Tensor:
    """Uniform [0, 1) images from a fixed seed, so a failure replays exactly."""
    return torch.rand(*shape, dtype=dtype, generator=torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def ref() -> dict[str, np.ndarray]:
    require_or_skip(
        GIST_REF_DIR / "inputs_48x64.npy", "LMgist reference arrays", env="MSPR_GIST_REF_DIR"
    )
    files = {
        "inputs": "inputs_48x64.npy",
        "gist": "gist_48x64.npy",  # canonical, single precision inside
        "gist_double": "gist_48x64_double.npy",
        "gabor": "gabor_48x64.npy",
        "prefilt": "prefilt_48x64.npy",
        "prefilt_double": "prefilt_48x64_double.npy",
        "stretched": "stretched_48x64.npy",
    }
    arrays = {key: np.load(GIST_REF_DIR / name) for key, name in files.items()}
    labels = json.loads((GIST_REF_DIR / "labels.json").read_text())["inputs_48x64"]
    assert labels[CONSTANT_ROW] == "const128"
    return arrays


@pytest.fixture(scope="module")
def gist() -> Gist:
    return Gist()


@pytest.fixture(scope="module")
def gist_nan() -> Gist:
    return Gist(constant_image="nan")


def _close(actual: torch.Tensor, expected: np.ndarray, atol: float) -> None:
    actual = actual.detach().cpu().double().numpy()
    assert actual.shape == expected.shape
    np.testing.assert_allclose(actual, expected, rtol=0, atol=atol, equal_nan=True)


# ----------------------------------------------------------------------------- reference


@pytest.mark.parametrize(
    ("dtype", "key", "atol"),
    [
        (torch.float32, "gist", 1e-5),
        (torch.float64, "gist_double", 1e-12),
        (torch.float64, "gist", 1e-6),  # double vs the single-precision canonical output
    ],
)
def test_gist_equals_lmgist(ref, gist_nan, dtype, key, atol):
    out = gist_nan.forward_gray(torch.from_numpy(ref["inputs"]).to(dtype))
    assert out.dtype == dtype and out.shape == (12, 512)
    _close(out, ref[key], atol)  # NaN row (constant image) included


@pytest.mark.parametrize(
    ("dtype", "key", "atol"), [(torch.float32, "gist", 1e-5), (torch.float64, "gist_double", 1e-10)]
)
def test_forward_rgb_in_unit_range_equals_lmgist(ref, gist, dtype, key, atol):
    # (B, 3, H, W) in [0, 1]: equal channels, so any gray conversion gives the reference input.
    images = torch.from_numpy(ref["inputs"] / 255).to(dtype)[:, None].expand(-1, 3, -1, -1)
    out = gist(images)
    keep = [i for i in range(12) if i != CONSTANT_ROW]
    _close(out[keep], ref[key][keep], atol)
    assert torch.equal(out[CONSTANT_ROW], torch.zeros(512, dtype=dtype))


def test_stretch_equals_reference(ref):
    inputs = torch.from_numpy(ref["inputs"])
    _close(stretch(inputs.float(), constant_image="nan"), ref["stretched"], 1e-4)
    # the file comes from the single-precision run, hence the float32-sized tolerance
    _close(stretch(inputs, constant_image="nan"), ref["stretched"], 1e-4)


@pytest.mark.parametrize(
    ("dtype", "key", "atol"),
    [(torch.float32, "prefilt", 5e-5), (torch.float64, "prefilt_double", 1e-12)],
)
def test_prefilter_equals_reference(ref, dtype, key, atol):
    stretched = stretch(torch.from_numpy(ref["inputs"]).to(dtype), constant_image="nan")
    out = prefilter(stretched, 4.0)
    assert out.dtype == dtype
    _close(out, ref[key], atol)


def test_functional_pipeline_equals_backbone(ref, gist_nan):
    inputs = torch.from_numpy(ref["inputs"])
    bank = create_gabor((8, 8, 8, 8), (112, 128))
    staged = gist_gabor(prefilter(stretch(inputs, constant_image="nan")), bank)
    expected = gist_nan.forward_gray(inputs)
    torch.testing.assert_close(staged, expected, rtol=0, atol=1e-14, equal_nan=True)


def test_gabor_bank_equals_reference(ref, gist_nan):
    _close(create_gabor((8, 8, 8, 8), (112, 128)), ref["gabor"], 1e-12)
    _close(gist_nan.gabor, ref["gabor"], 1e-12)
    assert {"gabor", "prefilter_gaussian"} <= set(gist_nan.state_dict())


# ----------------------------------------------------------------------------- by hand


def _grating(theta_deg: float, freq: float, size=(48, 64)) -> torch.Tensor:
    """127.5 + 127.5 sin(2 pi f (x cos + y sin)), x = column, y = row (downwards)."""
    rows, cols = (torch.arange(n, dtype=torch.float64) for n in size)
    y, x = torch.meshgrid(rows, cols, indexing="ij")
    t = math.radians(theta_deg)
    phase = 2 * math.pi * freq * (x * math.cos(t) + y * math.sin(t))
    return 127.5 + 127.5 * torch.sin(phase)


@pytest.mark.parametrize(
    ("theta_deg", "freq", "scale", "orientation"),
    [
        # peaks 0.3, 0.162, 0.0877, 0.0474 c/px; one-sided lobe at t = -theta, so the
        # filter theta_j = -phi (mod pi) answers a wave vector at angle phi.
        (0, 1 / 4, 0, 0),
        (0, 1 / 12, 2, 0),
        (45, 1 / 4, 0, 6),
        (45, 1 / 12, 2, 6),
        (90, 1 / 4, 0, 4),  # row index 28 of 112, radius in units of 1/Wp: 28/128 -> scale 0
        (135, 1 / 12, 2, 2),
    ],
)
def test_grating_excites_expected_channel(gist, theta_deg, freq, scale, orientation):
    out = gist.forward_gray(_grating(theta_deg, freq)[None])  # (1, 512)
    energy = out.reshape(4, 8, 16).sum(-1)  # (scale, orientation)
    s, j = divmod(int(energy.argmax()), 8)
    assert (s, j) == (scale, orientation)


def test_value_order_is_filter_then_column_major_blocks(gist):
    rng = np.random.default_rng(1)
    image = torch.full((48, 64), 100.0, dtype=torch.float64)
    image[0:12, 48:64] = torch.from_numpy(rng.uniform(0, 255, (12, 16)))  # row block 0, col block 3
    out = gist.forward_gray(image[None])[0]
    blocks = out.reshape(32, 4, 4)  # (filter, col_block, row_block)
    col, row = divmod(int(blocks.sum(0).argmax()), 4)
    assert (row, col) == (0, 3)
    # index = 16 k + 4 col_block + row_block
    assert int(out.reshape(32, 16).sum(0).argmax()) == 4 * 3 + 0


def test_output_size_and_custom_configuration(gist):
    assert gist.out_dim == 512 and gist.input_size == (48, 64)
    assert gist(_rand(2, 3, 48, 64)).shape == (2, 512)
    small = Gist(image_size=(128, 40), orientations_per_scale=(4, 6), number_blocks=2)
    assert small.out_dim == 10 * 4 and small.gabor.shape == (10, 192, 104)
    out = small(_rand(3, 1, 128, 40, dtype=torch.float64))
    assert out.shape == (3, 40) and out.dtype == torch.float64 and torch.isfinite(out).all()


def test_batched_equals_one_by_one(gist, monkeypatch):
    images = _rand(6, 3, 48, 64)
    # two images per internal Gabor chunk, so the chunk loop and its remainder run
    monkeypatch.setattr(gist_module, "_chunk_elements", lambda device: 2 * 32 * 112 * 128)
    batched = gist(images)
    single = torch.cat([gist(images[i : i + 1]) for i in range(6)])
    torch.testing.assert_close(batched, single, rtol=0, atol=1e-6)


def test_constant_image_rule(gist, gist_nan):
    images = _rand(5, 3, 48, 64)
    images[:3] = torch.tensor([0.0, 0.5, 1.0]).view(3, 1, 1, 1)  # constant images
    images[4] = images[2]
    images[4, :, 0, 0] -= 1e-3  # nearly constant: stretched to [0, 255] like the reference
    out = gist(images)
    assert torch.isfinite(out).all()
    assert torch.equal(out[:3], torch.zeros(3, 512))
    assert out[3].abs().sum() > 0 and out[4].abs().sum() > 0
    ref_rule = gist_nan(images)
    assert torch.isnan(ref_rule[:3]).all() and torch.equal(ref_rule[3:], out[3:])


def test_stretch_removes_scale_and_offset(gist):
    gray = _rand(3, 48, 64, dtype=torch.float64)
    expected = gist.forward_gray(gray)
    torch.testing.assert_close(gist.forward_gray(255 * gray + 7), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("gray", ["mean", "bt601"])
def test_gray_conversion(gist, gray):
    images = _rand(2, 3, 48, 64, dtype=torch.float64)
    chosen = Gist(gray=gray)
    lum = images.mean(1) if gray == "mean" else rgb_to_gray(images)[:, 0]
    torch.testing.assert_close(chosen(images), chosen.forward_gray(255 * lum), rtol=0, atol=1e-12)
    if gray == "bt601":
        assert not torch.allclose(chosen(images), gist(images))  # gist: the "mean" default


def test_prefilter_circulant_equals_fft_filter():
    x = _rand(3, 74, 74, dtype=torch.float64)
    circ = prefilter_circulant(74, 4.0)
    via_fft = torch.fft.ifft2(torch.fft.fft2(x) * prefilter_kernel(74, 4.0)).real
    torch.testing.assert_close(circ @ x @ circ.mT, via_fft, rtol=0, atol=1e-13)
    assert prefilter_kernel(74, 4.0)[0, 4] == pytest.approx(0.5)  # 0.5 at radius fc


def test_symmetric_indices_match_numpy_and_matlab():
    assert symmetric_indices(4, 2, 3).tolist() == [1, 0, 0, 1, 2, 3, 3, 2, 1]
    for length, before, after in [(5, 3, 2), (3, 7, 11), (50, 0, 88)]:
        expected = np.pad(np.arange(length), (before, after), mode="symmetric")
        assert symmetric_indices(length, before, after).tolist() == expected.tolist()


def test_block_edges_truncate_like_fix_linspace():
    assert block_edges(48, 4) == [0, 12, 24, 36, 48]
    assert block_edges(64, 4) == [0, 16, 32, 48, 64]
    assert block_edges(10, 4) == [0, 2, 5, 7, 10]


def test_prepare_is_resize_then_centre_crop(gist):
    wide = np.arange(48 * 128 * 3, dtype=np.uint32).reshape(48, 128, 3).astype(np.uint8)
    np.testing.assert_array_equal(gist.prepare(wide), wide[:, 32:96])  # scale 1: crop only
    tall = np.random.default_rng(0).integers(0, 256, (50, 64, 3), dtype=np.uint8)
    np.testing.assert_array_equal(gist.prepare(tall), tall[1:49])  # floor((50 - 48) / 2) = 1
    big = np.random.default_rng(0).integers(0, 256, (96, 128, 3)).astype(np.uint8)
    halved = big.reshape(48, 2, 64, 2, 3).astype(np.float64).mean((1, 3))  # INTER_AREA, x 1/2
    assert np.abs(gist.prepare(big).astype(np.float64) - halved).max() <= 0.5 + 1e-9
    frame = np.zeros((540, 960, 3), np.uint8)  # scale 48/540: 48 x 85, crop columns 10..74
    frame[:, 480:] = 255
    out = gist.prepare(frame)
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8
    assert (out[:, 31] == 0).all() and (out[:, 33] == 255).all()  # edge at 85/2 - 10 = 32.5
    assert resize_crop(frame[..., :1], (48, 64)).shape == (48, 64, 1)


def test_invalid_arguments_raise(gist):
    with pytest.raises(ValueError, match="constant_image"):
        Gist(constant_image="ones")
    with pytest.raises(ValueError, match="gray"):
        Gist(gray="luma")
    with pytest.raises(ValueError, match="image_size"):
        Gist(image_size=(3, 64))
    with pytest.raises(ValueError, match="images must be"):
        gist(_rand(1, 3, 40, 64))
    with pytest.raises(ValueError, match="images must be"):
        gist(_rand(1, 2, 48, 64))
    with pytest.raises(ValueError, match="float32 or float64"):
        gist(_rand(1, 3, 48, 64).half())


# ----------------------------------------------------------------------------- device


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize(("dtype", "atol"), [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_cuda_equals_cpu(dtype, atol):
    gist = Gist()
    images = _rand(5, 3, 48, 64, dtype=dtype)
    images[2] = 0.25  # constant image rule on the device too
    cpu = gist(images)
    cuda = gist.to("cuda")(images.to("cuda"))
    assert cuda.device.type == "cuda" and cuda.dtype == dtype
    torch.testing.assert_close(cuda.cpu(), cpu, rtol=0, atol=atol)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_equals_lmgist(ref):
    gist = Gist(constant_image="nan").to("cuda")
    _close(gist.forward_gray(torch.from_numpy(ref["inputs"]).float().cuda()), ref["gist"], 1e-5)
    _close(gist.forward_gray(torch.from_numpy(ref["inputs"]).cuda()), ref["gist_double"], 1e-12)
