"""HOUP against OpenCV's Gabor kernels and filter2D, scikit-image's LBP, and plain loops."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mspr_torch.features.block_pca import BlockPCA
from mspr_torch.features.houp import (
    HOUP,
    N_BINS,
    NEIGHBOUR_OFFSETS,
    gabor_kernels,
    gabor_responses,
    gray_levels,
    lbp_codes,
    uniform_bins,
)
from mspr_torch.features.pca import PCA
from tests.conftest import CORRIDOR_DIR, GARDENS_POINT_DIR, require_or_skip

skimage_feature = pytest.importorskip("skimage.feature", reason="needs scikit-image (dev extra)")
# float images on purpose: the ties our exact responses rely on are compared as floats too
pytestmark = pytest.mark.filterwarnings("ignore:Applying `local_binary_pattern` to floating-point")


def uint8_frames(n: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    """(n, 3, h, w) frames on the 1/255 grid with smooth structure, a flat patch and noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for _ in range(n):
        base = np.sin(xx / rng.uniform(2, 9) + rng.uniform(0, 6)) * np.cos(yy / rng.uniform(2, 9))
        img = 120 + 70 * base[..., None] * rng.uniform(0.4, 1.0, 3) + rng.normal(0, 12, (h, w, 3))
        img[: h // 3, : w // 3] = 200  # flat: neighbours equal, codes decided by ties
        out.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
    return torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2).float() / 255


# --- Gabor stage ------------------------------------------------------------------------


@pytest.mark.parametrize("wavelength,sigma,aspect", [(4.0, 1.0, 0.5), (8.0, 3.0, 1.0), (5.5, 2.2, 0.7)])
def test_gabor_kernels_equal_opencv(wavelength, sigma, aspect):
    half = 7
    ours = gabor_kernels(6, wavelength, sigma, aspect, half).numpy()
    for n in range(6):
        ref = cv2.getGaborKernel((2 * half + 1,) * 2, sigma, n * np.pi / 6, wavelength, aspect, 0,
                                 ktype=cv2.CV_64F)
        np.testing.assert_allclose(ours[n], ref, rtol=0, atol=1e-12)
    # theta = 0 answers vertical stripes: the kernel varies along a row, not down a column
    assert np.allclose(ours[0][:, half], ours[0][half, half] * np.exp(
        -(aspect * np.arange(-half, half + 1)) ** 2 / (2 * sigma**2)))


def test_bank_is_the_rounded_opencv_kernel():
    bb = HOUP(wavelength=6.0, sigma=1.5, aspect=0.5, quantisation_bits=10)
    assert bb.half_size == 9  # ceil(3 sigma / aspect)
    ref = np.stack([cv2.getGaborKernel((19, 19), 1.5, n * np.pi / 6, 6.0, 0.5, 0, ktype=cv2.CV_64F)
                    for n in range(6)])
    np.testing.assert_array_equal(bb.gabor.numpy(), np.round(ref * 1024))


def test_gabor_responses_equal_filter2d_and_float64_conv2d():
    bb = HOUP(image_size=(30, 40), blocks=2, wavelength=5.0, sigma=2.0, aspect=0.6)
    gray = gray_levels(uint8_frames(3, 30, 40))  # [3,30,40]
    got = gabor_responses(gray, bb.gabor)
    assert got.dtype == torch.float32  # exact integers below 2**24 on the CPU
    half = bb.half_size
    pad = F.pad(gray.double()[:, None], (half,) * 4, mode="reflect")
    conv64 = F.conv2d(pad, bb.gabor[:, None])
    assert torch.equal(got.double(), conv64)  # exact integers: no rounding was needed
    for b in range(3):
        for k in range(bb.orientations):
            # filter2D correlates with the kernel around its centre, BORDER_REFLECT_101 by default
            ref = cv2.filter2D(gray[b].double().numpy(), cv2.CV_64F, bb.gabor[k].numpy())
            np.testing.assert_array_equal(got[b, k].double().numpy(), np.round(ref))


def test_gray_levels_are_integer_bt601():
    x = uint8_frames(2, 8, 9, seed=4)
    rgb = np.round(x.numpy() * 255).astype(np.int64)
    ref = (299 * rgb[:, 0] + 587 * rgb[:, 1] + 114 * rgb[:, 2] + 500) // 1000
    assert torch.equal(gray_levels(x), torch.from_numpy(ref).float())
    assert torch.equal(gray_levels(x.double()), gray_levels(x))
    assert torch.equal(gray_levels(x[:, :1]), torch.from_numpy(rgb[:, 0]).float())


# --- LBP stage --------------------------------------------------------------------------


def test_all_256_patterns_land_in_scikit_image_nri_uniform_bins():
    """One 3 x 3 image per code: axis neighbours +-1, corners +-10, so scikit-image's
    interpolated diagonal (0.5 corner + 0.21 (two axis neighbours) + 0.09 centre) keeps
    the corner's sign and both methods see the same pattern."""
    table = uniform_bins()
    for code in range(256):
        img = np.zeros((3, 3))
        for p, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
            sign = 1.0 if (code >> p) & 1 else -1.0
            img[1 + dr, 1 + dc] = sign * (10.0 if dr and dc else 1.0)
        ours = int(lbp_codes(torch.from_numpy(img))[0, 0])
        assert ours == code
        ref = skimage_feature.local_binary_pattern(img, P=8, R=1, method="nri_uniform")[1, 1]
        assert int(table[code]) == int(ref), f"code {code:08b}"
    # 58 uniform codes, one bin each, the other 198 share bin 58
    counts = torch.bincount(table, minlength=N_BINS)
    assert counts[:58].eq(1).all() and int(counts[58]) == 198


def test_block_histograms_equal_scikit_image_on_the_interior():
    """Images f(row) + g(col): bilinear interpolation is exact there, so the circular and
    the square neighbourhoods give the same codes; scikit-image codes the border too
    (neighbours outside count as 0), we do not, so its border is dropped before counting."""
    h, w, k = 20, 27, 6
    rng = np.random.default_rng(1)
    images = np.stack([rng.normal(size=(h, 1)) + rng.normal(size=(1, w)) for _ in range(2 * k)])
    bb = HOUP(image_size=(h, w), blocks=(2, 3), orientations=k, sigma=1.0, wavelength=4.0)
    got = bb.histograms(torch.from_numpy(images).view(2, k, h, w)).view(2, 6, k, N_BINS)
    rows, cols = [0, 10, 20], [0, 9, 18, 27]  # int(i H / rows), int(j W / cols)
    for b in range(2):
        for f in range(k):
            codes = skimage_feature.local_binary_pattern(images[b * k + f], 8, 1, "nri_uniform")
            for i in range(2):
                for j in range(3):
                    r0, r1 = max(rows[i], 1), min(rows[i + 1], h - 1)
                    c0, c1 = max(cols[j], 1), min(cols[j + 1], w - 1)
                    block = codes[r0:r1, c0:c1].astype(int).ravel()
                    ref = np.bincount(block, minlength=N_BINS) / block.size
                    np.testing.assert_allclose(got[b, i * 3 + j, f].numpy(), ref, rtol=0, atol=1e-15)
    # scikit-image's own border codes differ: its full-image histogram is another one
    full = skimage_feature.local_binary_pattern(images[0], 8, 1, "nri_uniform").astype(int)
    interior = full[1:-1, 1:-1]
    assert not np.array_equal(np.bincount(full.ravel(), minlength=59) / full.size,
                              np.bincount(interior.ravel(), minlength=59) / interior.size)


def plain_houp(image: np.ndarray, bb: HOUP) -> np.ndarray:
    """The descriptor by loops: gray, filter2D, a 3 x 3 LBP per pixel, counts per block."""
    rgb = np.round(image * 255).astype(np.int64)  # [3,H,W]
    gray = ((299 * rgb[0] + 587 * rgb[1] + 114 * rgb[2] + 500) // 1000).astype(np.float64)
    h, w = gray.shape
    rows = [int(i * h / bb.blocks[0]) for i in range(bb.blocks[0])] + [h]
    cols = [int(j * w / bb.blocks[1]) for j in range(bb.blocks[1])] + [w]
    table = uniform_bins().numpy()
    hist = np.zeros((bb.blocks[0] * bb.blocks[1], bb.orientations, N_BINS))
    for k in range(bb.orientations):
        resp = np.round(cv2.filter2D(gray, cv2.CV_64F, bb.gabor[k].numpy()))
        for r in range(1, h - 1):
            for c in range(1, w - 1):
                code = sum(int(resp[r + dr, c + dc] >= resp[r, c]) << p
                           for p, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS))
                block = (np.searchsorted(rows, r, side="right") - 1) * bb.blocks[1] + (
                    np.searchsorted(cols, c, side="right") - 1)
                hist[block, k, table[code]] += 1
    return (hist / hist.sum(axis=2, keepdims=True)).ravel()


def test_forward_equals_plain_loops():
    bb = HOUP(image_size=(18, 23), blocks=(2, 3), wavelength=4.0, sigma=1.0, aspect=0.5)
    x = uint8_frames(2, 18, 23, seed=2)
    got = bb(x.double())
    assert got.shape == (2, bb.out_dim) and bb.out_dim == 6 * 6 * 59
    for b in range(2):
        np.testing.assert_allclose(got[b].numpy(), plain_houp(x[b].numpy(), bb), rtol=0, atol=1e-15)


def test_bit_identical_across_dtypes_and_batches():
    bb = HOUP()
    x = uint8_frames(5, 48, 64, seed=3)
    out = bb(x)
    assert out.dtype == torch.float32
    assert torch.equal(bb(x.double()).float(), out)
    assert torch.equal(torch.cat([bb(x[i : i + 1]) for i in range(5)]), out)
    # a flat frame: every neighbour ties with its centre -> all 8 bits -> bin 57 only
    flat = bb(torch.full((1, 3, 48, 64), 0.5)).view(9, 6, N_BINS)
    assert flat[..., 57].eq(1).all() and flat.sum() == 54


def test_bad_input_names_the_value():
    with pytest.raises(ValueError, match=r"image_size 6 x 40 is too small for a 5 x 3 block grid"):
        HOUP(image_size=(6, 40), blocks=(5, 3), sigma=0.5, aspect=1.0)
    with pytest.raises(ValueError, match=r"half_size 12\).*10 x 64"):
        HOUP(image_size=(10, 64), sigma=2.0, aspect=0.5)
    with pytest.raises(ValueError, match="blocks"):
        HOUP(blocks=(3, 0))
    with pytest.raises(ValueError, match="wavelength"):
        HOUP(wavelength=0)
    bb = HOUP()
    with pytest.raises(ValueError, match=r"\(B, C, 48, 64\).*\(2, 3, 32, 64\)"):
        bb(torch.rand(2, 3, 32, 64))


# --- per-block PCA ----------------------------------------------------------------------


def test_block_pca_equals_per_block_pca_then_min_max(tmp_path):
    rng = np.random.default_rng(5)
    x = torch.from_numpy(rng.gamma(2.0, size=(90, 4 * 30)) @ np.kron(np.eye(4), rng.normal(size=(30, 30))))
    bp = BlockPCA(blocks=(2, 2), n_components=6).fit(x)
    parts = []
    for i in range(4):
        block = x[:, 30 * i : 30 * (i + 1)].numpy()
        centred = block - block.mean(0)
        vt = np.linalg.svd(centred, full_matrices=False)[2][:6]
        vt *= np.sign(vt[np.arange(6), np.abs(vt).argmax(1)])[:, None]  # PCA's sign rule
        y = centred @ vt.T
        parts.append((y - y.min(0)) / (y.max(0) - y.min(0)))
    ref = np.concatenate(parts, axis=1)
    out = bp(x)
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-10)
    assert out.min() > -1e-12 and out.max() < 1 + 1e-12 and bp.out_dim == 24 and bp.in_dim == 120
    # checkpoints rebuild a plain PCA from the state_dict: same output, and BlockPCA itself too
    torch.save(bp.state_dict(), tmp_path / "pca.pt")
    state = torch.load(tmp_path / "pca.pt", weights_only=True)
    plain, again = PCA(), BlockPCA(blocks=4, n_components=6)
    plain.load_state_dict(state)
    again.load_state_dict(state)
    torch.testing.assert_close(plain(x), out, rtol=0, atol=0)
    torch.testing.assert_close(again(x), out, rtol=0, atol=0)
    unscaled = BlockPCA(blocks=4, n_components=6, scale_to_unit=False).fit(x)
    np.testing.assert_allclose(unscaled(x)[:, :6].abs().numpy(), np.abs(
        (x[:, :30].numpy() - x[:, :30].numpy().mean(0)) @ np.linalg.svd(
            x[:, :30].numpy() - x[:, :30].numpy().mean(0), full_matrices=False)[2][:6].T), atol=1e-10)


def test_block_pca_errors_name_the_value():
    x = torch.rand(40, 9 * 10, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"n_components=70 per block .* N=40 frames"):
        BlockPCA(blocks=(3, 3), n_components=70).fit(x)
    with pytest.raises(ValueError, match="multiple of blocks=9"):
        BlockPCA(blocks=(3, 3), n_components=5).fit(x[:, :50])
    with pytest.raises(ValueError, match="exceeds the block size 10"):
        BlockPCA(blocks=9, n_components=12).fit(x)
    x[3, 17] = float("nan")
    with pytest.raises(ValueError, match=r"row \(frame\) 3, column 17"):
        BlockPCA(blocks=9, n_components=5).fit(x)


def test_block_pca_variance_fraction_is_shared_by_every_block():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.normal(size=(60, 3 * 8)) * np.tile(0.5 ** np.arange(8), 3))
    bp = BlockPCA(blocks=3, n_components=None, variance_fraction=0.9).fit(x)
    p = bp.out_dim // 3
    ratios = bp.explained_variance_ratio.view(3, p)
    assert (ratios.sum(1) >= 0.9 - 1e-12).all()
    assert (ratios[:, :-1].sum(1) < 0.9).any()  # one fewer would miss in some block


# --- real frames ------------------------------------------------------------------------


def _houp_of(route, bb: HOUP) -> torch.Tensor:
    from mspr_torch.features.base import to_tensor

    return bb(to_tensor(np.stack([bb.prepare(route.image(i)) for i in range(len(route))]))).double()


def test_houp_recognises_real_places():
    """HOUP -> BlockPCA (40 per block, fitted on the reference) -> 1-NN Spearman, R@1.

    GardensPoint day_left -> day_right, every 4th frame, correct within one sampled frame:
    measured 0.94 (the Gabor parameters were chosen on this day pair, so it is a
    regression floor, 0.85). Corridor ref -> query (not used in that choice), its ground
    truth file: measured 0.333, floor 0.25 (chance about 0.045)."""
    from mspr_torch.data import Route, list_images
    from mspr_torch.data.loaders import load_corridor
    from mspr_torch.eval.metrics import recall_at_1
    from mspr_torch.methods.spearman import spearman_nearest_neighbour

    root = require_or_skip(GARDENS_POINT_DIR, "GardensPoint Walking")
    bb = HOUP()
    ref, qry = (_houp_of(Route(n, frames=list_images(root / n)[::4]), bb) for n in ("day_left", "day_right"))
    pca = BlockPCA(blocks=bb.blocks, n_components=40).fit(ref)
    match = spearman_nearest_neighbour(pca(qry), pca(ref))
    r1 = float(((match.index - torch.arange(50)).abs() <= 1).double().mean())
    assert r1 >= 0.85, r1

    pair = load_corridor(data_dir=require_or_skip(CORRIDOR_DIR, "Corridor"))
    ref, qry = _houp_of(pair.reference, bb), _houp_of(pair.query, bb)
    pca = BlockPCA(blocks=bb.blocks, n_components=40).fit(ref)
    r1 = recall_at_1(spearman_nearest_neighbour(pca(qry), pca(ref)), pair.ground_truth)
    assert r1 >= 0.25, r1
