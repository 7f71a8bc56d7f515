"""Gist descriptor (Oliva & Torralba, IJCV 2001), reproducing Torralba's LabelMe ``LMgist``.

The holistic scene descriptor used by Chen, Jacobson, Milford et al. as a place
recognition feature: the image is stretched to [0, 255], whitened and contrast
normalised ("prefilter"), filtered by a bank of one-sided Gabor transfer
functions in the frequency domain, and the modulus of each filter response is
averaged over a ``number_blocks x number_blocks`` grid. With the defaults
(4 scales x 8 orientations, 4 x 4 blocks) a grayscale image gives 512 values.

Everything is checked against ``LMgist`` (CSAILVision/LabelMeToolbox, run under
GNU Octave); see ``tests/features/test_gist.py`` and the reference folder
``$MSPR_GIST_REF_DIR`` (default ``<project>/../shared/gist_ref``). The numbered
notes below are the steps of ``LMgist`` and the quirks we keep on purpose.

1. **Gray.** ``LMgist`` converts colour with ``mean(img, 3)``: the plain channel
   mean, not BT.601 luma. ``gray="mean"`` (default) does the same;
   ``gray="bt601"`` uses :func:`~mspr_torch.features.base.rgb_to_gray` instead.
2. **Resize** (``prepare``, OpenCV, CPU): ``imresizecrop(img, image_size,
   'bilinear')``, i.e. scale by ``max(H/H0, W/W0)`` so the image covers the
   target, round the new size (half away from zero), resize, then crop the
   centre with offsets ``floor((new - target) / 2)``. See :func:`resize_crop`.
   ``LMgist`` converts to gray before resizing; we resize the uint8 RGB frame and
   convert in ``forward`` (both steps are linear, so only uint8 rounding differs).
3. **Value scale.** ``LMgist`` works on [0, 255]. ``forward`` takes images in
   [0, 1] (the :class:`~mspr_torch.features.base.Backbone` contract) and multiplies
   by 255; :meth:`Gist.forward_gray` takes (B, H, W) arrays already in the
   reference convention (e.g. the reference ``inputs_48x64.npy``, values in
   [0, 255]). The first step stretches every image to exactly [0, 255], so the
   input scale and offset do not change the result (up to float rounding); the
   stretch is what fixes the range that ``log(img + 1)`` in the prefilter sees.
4. **Stretch.** ``img <- 255 * (img - min) / max(img - min)`` per image, in this
   operation order. For a constant image this is 0/0 and the reference returns
   an all-NaN gist. Our rule is ``constant_image``: ``"zeros"`` (default) maps the
   stretched image to 0, which makes the whole pipeline give exactly 0, the
   value a constant image tends to without the stretch (whitening removes the
   DC); ``"nan"`` reproduces the reference's NaN. Only an exactly constant image
   is special: any non-zero range is stretched to [0, 255], as in the reference.
5. **Prefilter** (``fc_prefilt``, 4 in ``LMgist``): ``x = log(img + 1)``; pad 5 on
   every side with MATLAB ``'symmetric'`` padding (mirror including the edge),
   then pad only bottom/right to an even square ``n x n``,
   ``n = max(H + 10, W + 10)`` rounded up to even; whiten with the Gaussian
   ``exp(-(fx^2 + fy^2) / s1^2)``, ``s1 = fc / sqrt(ln 2)``, on the integer
   frequency grid of that square: ``out = x - lowpass(x)``; divide by
   ``0.2 + sqrt(|lowpass(out^2)|)``; crop back to H x W. The one-sided square
   padding therefore affects the result, as in the reference. The Gaussian is
   separable, so the low-pass is applied as ``C @ X @ C.T`` with an n x n
   circulant ``C`` (:func:`prefilter_circulant`): the same linear map as the
   FFT product, and faster on sizes such as 74 = 2 x 37.
6. **Gabor bank** (``createGabor``) on the padded grid ``Hp x Wp = (H + 2b) x
   (W + 2b)``, ``b = boundary_extension`` (``LMgist`` forces 32). Filter
   ``k`` (scale ``s``, orientation ``j`` of ``o_s``): ``f0 = 0.3 / 1.85^s``,
   ``theta = j pi / o_s``, ``G = exp(-3.5 (r / Wp / f0 - 1)^2 - 2 pi (o_s^2 / 64)
   t'^2)`` with ``t' = atan2(fy, fx) + theta`` wrapped once into [-pi, pi]. The
   radius is divided by the padded **width** on both axes, so on a non-square
   grid the filters are circular in DFT-index space. The grids are MATLAB's
   ``-N/2 : N/2-1`` moved to FFT order (for an odd N these are half-integers; we
   keep that too). The filters are **one-sided** (one lobe at ``t = -theta``, no
   Hermitian partner), so responses are complex and their modulus is an
   envelope. Scale 0 is the highest frequency (0.3, 0.162, 0.0877, 0.0474
   cycles/pixel horizontally). Orientation ``j`` answers a wave vector at angle
   ``-theta_j`` (mod pi) in (column, row-downwards) coordinates: with 8
   orientations, j = 0 vertical stripes (intensity varies along a row), j = 4
   horizontal stripes, j = 6 a wave vector pointing down-right at 45 degrees.
7. **Gabor stage**: pad the prefiltered image by ``b`` ('symmetric'), ``F =
   fft2``, for each filter ``|ifft2(F G_k)|`` cropped back to H x W, then the mean
   over blocks with row edges ``fix(linspace(0, H, nb + 1))`` and column edges
   ``fix(linspace(0, W, nb + 1))`` (truncated toward zero when not divisible).
   One-sided filters rule out real FFTs here: each filter costs one complex
   inverse 2-D FFT per image, done batched over chunks of images to bound memory
   (the product with the real bank is a real multiply on the (re, im) view, the
   chunk buffers are reused, and crop + block means are one matrix product).
8. **Value order** of the ``D = sum(orientations) * nb^2`` outputs: filter-major,
   filter ``k = sum(o_0..o_{s-1}) + j`` (``8 s + j`` by default); inside a filter
   the ``nb^2`` block means in MATLAB column-major order, row block fastest:
   ``index = nb^2 k + nb col_block + row_block``. For the default,
   ``gist.reshape(B, 4, 8, 4, 4)`` has axes ``[image, scale, orientation,
   col_block, row_block]``. No final normalisation (no L2, no PCA).
9. **Precision.** ``LMgist`` runs in single precision; float32 inputs run the
   whole pipeline in float32 (matches the canonical output to < 1e-6), float64
   inputs run it in float64 (matches the all-double reference to ~1e-15). The
   fixed filters are float64 buffers, cast to the input dtype in ``forward``
   (calling ``.float()`` on the module rounds them, after which float64 inputs
   lose that precision).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from mspr_torch.features.base import Backbone, rgb_to_gray

#: Values of ``Gist(gray=...)``.
GRAY_CONVERSIONS = ("mean", "bt601")
#: Values of ``Gist(constant_image=...)``.
CONSTANT_IMAGE_RULES = ("zeros", "nan")
#: Values of ``Gist(resize_interpolation=...)``.
RESIZE_INTERPOLATIONS = ("auto", "linear", "area")

_PREFILTER_PAD = 5  # LMgist prefilt: w = 5


# ----------------------------------------------------------------------------- helpers


def symmetric_indices(
    length: int, before: int, after: int, *, device: torch.device | None = None
) -> torch.Tensor:
    """Source indices of MATLAB ``padarray(..., 'symmetric')`` along one axis.

    The mirror includes the edge sample (numpy ``mode='symmetric'``) and repeats
    with period ``2 * length``, so pads longer than the axis are handled as MATLAB does.

    Args:
        length: size of the axis before padding.
        before: samples added before index 0.
        after: samples added after the last index.
        device: device of the result.

    Returns:
        (before + length + after,) int64 indices into the unpadded axis.
    """
    if length < 1:
        raise ValueError(f"length must be >= 1, got {length}")
    if before < 0 or after < 0:
        raise ValueError(f"before and after must be >= 0, got {before} and {after}")
    pos = torch.arange(-before, length + after, device=device).remainder(2 * length)
    return torch.where(pos >= length, 2 * length - 1 - pos, pos)


def block_edges(length: int, number_blocks: int) -> list[int]:
    """Block boundaries of ``LMgist``'s ``downN``: ``fix(linspace(0, length, number_blocks + 1))``.

    Args:
        length: axis size (H or W).
        number_blocks: blocks along the axis.

    Returns:
        ``number_blocks + 1`` increasing integers from 0 to ``length``.
    """
    step = length / number_blocks
    return [int(i * step) for i in range(number_blocks)] + [length]


def _mean_matrix(length: int, number_blocks: int, dtype: torch.dtype) -> torch.Tensor:
    """(nb, length) matrix whose row i averages the samples of block i."""
    edges = block_edges(length, number_blocks)
    mat = torch.zeros(number_blocks, length, dtype=dtype)
    for i in range(number_blocks):
        mat[i, edges[i] : edges[i + 1]] = 1.0 / (edges[i + 1] - edges[i])
    return mat


def _matlab_fft_grid(n: int) -> torch.Tensor:
    """MATLAB ``fftshift(-n/2 : n/2-1)`` in float64: frequency indices in FFT order."""
    return torch.fft.fftshift(torch.arange(n, dtype=torch.float64) - n / 2)


def _prefilter_side(height: int, width: int) -> int:
    """Side of the even square the prefilter works on."""
    n = max(height, width) + 2 * _PREFILTER_PAD
    return n + n % 2


def create_gabor(
    orientations_per_scale: Sequence[int], size: tuple[int, int]
) -> torch.Tensor:
    """Gabor transfer functions of ``createGabor`` (float64, unshifted FFT order).

    Args:
        orientations_per_scale: orientations o_s per scale; scale 0 is the
            highest frequency (f0 = 0.3 / 1.85^s cycles/pixel).
        size: (Hp, Wp) grid of the padded image, ``image_size + 2 * boundary_extension``.

    Returns:
        (K, Hp, Wp) real transfer functions, K = sum(orientations_per_scale),
        filter k = sum(o_0..o_{s-1}) + j for scale s, orientation j; DC at [0, 0].
    """
    hp, wp = (int(v) for v in size)
    if hp < 1 or wp < 1:
        raise ValueError(f"size must be two positive ints, got {tuple(size)}")
    fx = _matlab_fft_grid(wp)[None, :]  # (1, Wp) column frequency index
    fy = _matlab_fft_grid(hp)[:, None]  # (Hp, 1) row frequency index
    radius = torch.sqrt(fx**2 + fy**2)  # (Hp, Wp)
    angle = torch.atan2(fy.expand(hp, wp), fx.expand(hp, wp))  # (Hp, Wp)
    filters = []
    for s, n_orient in enumerate(orientations_per_scale):
        f0 = 0.3 / 1.85**s
        angular = 16 * n_orient**2 / 32**2
        for j in range(n_orient):
            tr = angle + math.pi / n_orient * j
            # wrap once into [-pi, pi] (torch.where: bool * float would round 2 pi to float32)
            tr = torch.where(tr < -math.pi, tr + 2 * math.pi, tr)
            tr = torch.where(tr > math.pi, tr - 2 * math.pi, tr)
            filters.append(
                torch.exp(-10 * 0.35 * (radius / wp / f0 - 1) ** 2 - 2 * angular * math.pi * tr**2)
            )
    return torch.stack(filters)  # (K, Hp, Wp)


def prefilter_kernel(side: int, fc: float = 4.0) -> torch.Tensor:
    """Gaussian low-pass of ``prefilt`` on the ``side x side`` square (float64, FFT order).

    Args:
        side: even side n of the padded square.
        fc: cut-off; the kernel is 0.5 at radius fc (frequency indices of the square).

    Returns:
        (n, n) real transfer function ``exp(-(fx^2 + fy^2) / s1^2)``, DC at [0, 0].
    """
    s1 = fc / math.sqrt(math.log(2))
    f = _matlab_fft_grid(side)
    return torch.exp(-(f[None, :] ** 2 + f[:, None] ** 2) / s1**2)  # (n, n)


def prefilter_circulant(side: int, fc: float = 4.0) -> torch.Tensor:
    """The prefilter low-pass as a circulant matrix (float64): ``C @ X @ C.T`` equals
    ``real(ifft2(fft2(X) * prefilter_kernel(side, fc)))`` for any (n, n) X.

    The Gaussian transfer function is separable, ``g(fx) g(fy)``, so the 2-D circular
    filter is the 1-D one along rows then columns; ``C[i, j] = c[(i - j) mod n]`` with
    ``c = real(ifft(g))``. Two small matmuls beat FFTs on the awkward square sizes
    (74 = 2 x 37 for 48 x 64).

    Args:
        side: even side n of the padded square.
        fc: cut-off, as :func:`prefilter_kernel`.

    Returns:
        (n, n) symmetric matrix.
    """
    s1 = fc / math.sqrt(math.log(2))
    taps = torch.fft.ifft(torch.exp(-_matlab_fft_grid(side) ** 2 / s1**2)).real  # (n,)
    idx = torch.arange(side)
    return taps[(idx[:, None] - idx[None, :]).remainder(side)]  # (n, n)


def stretch(images: torch.Tensor, *, constant_image: str = "zeros") -> torch.Tensor:
    """``LMgist``'s per-image stretch: ``255 * (img - min) / max(img - min)``.

    Args:
        images: (B, H, W) float grayscale, any scale.
        constant_image: ``"zeros"``: a constant image becomes all 0; ``"nan"``:
            all NaN (0/0, as the reference).

    Returns:
        (B, H, W) in [0, 255], same dtype and device.
    """
    _check_gray(images)
    _check_choice("constant_image", constant_image, CONSTANT_IMAGE_RULES)
    shifted = images - images.amin(dim=(-2, -1), keepdim=True)
    top = shifted.amax(dim=(-2, -1), keepdim=True)  # (B, 1, 1)
    if constant_image == "zeros":
        top = torch.where(top > 0, top, torch.ones_like(top))  # shifted is 0 there
    return 255 * shifted / top


def _prefilter(
    images: torch.Tensor, circulant: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor
) -> torch.Tensor:
    """Prefilter with the (n, n) low-pass circulant and square-padding indices (n,), (n,)."""
    _, h, w = images.shape
    p = _PREFILTER_PAD
    x = torch.log(images + 1)
    x = x[:, rows[:, None], cols[None, :]]  # (B, H, W) -> (B, n, n)
    out = x - circulant @ x @ circulant.mT  # whitening
    # local contrast: the low-pass of out^2 is only needed on the crop
    local = circulant[p : p + h] @ (out * out) @ circulant[p : p + w].mT  # (B, H, W)
    return out[:, p : p + h, p : p + w] / (0.2 + torch.sqrt(local.abs()))


def _square_indices(height: int, width: int, device: torch.device | None) -> tuple:
    """Row and column source indices: symmetric pad 5, then symmetric 'post' pad to n x n."""
    n = _prefilter_side(height, width)
    out = []
    for length in (height, width):
        inner = symmetric_indices(length, _PREFILTER_PAD, _PREFILTER_PAD, device=device)
        padded = length + 2 * _PREFILTER_PAD
        outer = symmetric_indices(padded, 0, n - padded, device=device)
        out.append(inner[outer])
    return tuple(out)


def prefilter(images: torch.Tensor, fc: float = 4.0) -> torch.Tensor:
    """``prefilt``: whitening and local contrast normalisation (step 5 of the module notes).

    Args:
        images: (B, H, W) float, stretched to [0, 255] (the output of :func:`stretch`).
        fc: ``fc_prefilt``.

    Returns:
        (B, H, W) prefiltered images, same dtype and device.
    """
    _check_gray(images)
    _, h, w = images.shape
    circulant = prefilter_circulant(_prefilter_side(h, w), fc).to(images)
    rows, cols = _square_indices(h, w, images.device)
    return _prefilter(images, circulant, rows, cols)


def _gabor_energy(
    images: torch.Tensor,
    bank: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
    pool_rows: torch.Tensor,
    pool_cols: torch.Tensor,
    boundary_extension: int,
) -> torch.Tensor:
    """Gabor stage with precomputed pieces; returns (B, K, nb_rows, nb_cols) block means."""
    b, h, w = images.shape
    k, hp, wp = bank.shape
    be = boundary_extension
    nr, nc = pool_rows.shape[0], pool_cols.shape[0]
    # crop + block means as one (H * W, nb_rows * nb_cols) matrix: P[(i, j), (r, c)] = R[r, i] C[c, j]
    pool = (pool_rows.T[:, None, :, None] * pool_cols.T[None, :, None, :]).reshape(h * w, nr * nc)
    padded = images[:, rows[:, None], cols[None, :]]  # (B, H, W) -> (B, Hp, Wp)
    spectrum = torch.view_as_real(torch.fft.fft2(padded))  # (B, Hp, Wp, 2) real view
    # the real bank repeated on the (re, im) axis: a plain real product, no complex promotion
    bank2 = bank[..., None].expand(k, hp, wp, 2).contiguous()
    out = images.new_empty(b, k, nr * nc)
    # images per step: bounds the (b', K, Hp, Wp) complex intermediates, reused across steps
    step = min(b, max(1, _chunk_elements(images.device) // (k * hp * wp)))
    prod = torch.empty(step, k, hp, wp, 2, dtype=images.dtype, device=images.device)
    resp = torch.empty(step, k, hp, wp, dtype=prod.dtype.to_complex(), device=images.device)
    mag = images.new_empty(step, k, h, w)
    for start in range(0, b, step):
        n = min(step, b - start)
        torch.mul(spectrum[start : start + n, None], bank2, out=prod[:n])  # F G_k
        z = torch.fft.ifft2(torch.view_as_complex(prod[:n]), out=resp[:n])  # (b', K, Hp, Wp)
        a = torch.abs(z[..., be : be + h, be : be + w], out=mag[:n])  # (b', K, H, W)
        torch.mm(a.view(n * k, h * w), pool, out=out[start : start + n].view(n * k, nr * nc))
    return out.view(b, k, nr, nc)


def gist_gabor(
    images: torch.Tensor,
    bank: torch.Tensor,
    *,
    number_blocks: int = 4,
    boundary_extension: int = 32,
) -> torch.Tensor:
    """``gistGabor`` of ``LMgist``: block means of the Gabor envelopes, in reference order.

    Args:
        images: (B, H, W) float prefiltered images (output of :func:`prefilter`).
        bank: (K, H + 2b, W + 2b) transfer functions (:func:`create_gabor`), b = boundary_extension.
        number_blocks: nb, blocks per side.
        boundary_extension: b, symmetric padding before the FFT.

    Returns:
        (B, K * nb^2) with index ``nb^2 k + nb col_block + row_block``.
    """
    _check_gray(images)
    _, h, w = images.shape
    be = boundary_extension
    if bank.ndim != 3 or tuple(bank.shape[1:]) != (h + 2 * be, w + 2 * be):
        raise ValueError(
            f"bank must have shape (K, {h + 2 * be}, {w + 2 * be}) for images {h}x{w} and "
            f"boundary_extension {be}, got {tuple(bank.shape)}"
        )
    dev = images.device
    energy = _gabor_energy(
        images,
        bank.to(images),
        symmetric_indices(h, be, be, device=dev),
        symmetric_indices(w, be, be, device=dev),
        _mean_matrix(h, number_blocks, images.dtype).to(dev),
        _mean_matrix(w, number_blocks, images.dtype).to(dev),
        be,
    )
    return energy.transpose(-1, -2).flatten(1)  # (B, K, row, col) -> (B, K, col, row) -> (B, D)


def _chunk_elements(device: torch.device) -> int:
    """Complex values per Gabor chunk: 2^19 on CPU (4 MiB in complex64, about one 48 x 64
    image's 32 responses, which stays in cache), 2^25 on accelerators."""
    return 1 << 19 if device.type == "cpu" else 1 << 25


def resize_crop(
    image: np.ndarray, size: tuple[int, int], interpolation: str = "auto"
) -> np.ndarray:
    """``imresizecrop``: scale to cover ``size``, then crop the centre.

    The scale is ``max(H/H0, W/W0)``, the new size ``round(H0 * scale), round(W0 *
    scale)`` (half away from zero, as MATLAB), and the crop starts at ``floor((new -
    target) / 2)``. ``interpolation``: ``"linear"`` is OpenCV ``INTER_LINEAR``
    (bilinear, the same half-pixel-centre convention as MATLAB ``imresize``, without
    antialiasing, like Octave's ``imresize``); ``"area"`` is ``INTER_AREA``;
    ``"auto"`` uses ``INTER_AREA`` when shrinking (closest to MATLAB's bilinear,
    which antialiases by widening the kernel when shrinking) and ``INTER_LINEAR``
    otherwise.

    Args:
        image: (H0, W0) or (H0, W0, C) array (uint8 or float).
        size: (H, W) target.
        interpolation: one of ``RESIZE_INTERPOLATIONS``.

    Returns:
        (H, W) or (H, W, C) array of the input dtype.
    """
    _check_choice("interpolation", interpolation, RESIZE_INTERPOLATIONS)
    if image.ndim not in (2, 3) or min(image.shape[:2]) < 1:
        raise ValueError(f"image must be (H0, W0) or (H0, W0, C), got shape {image.shape}")
    h, w = size
    h0, w0 = image.shape[:2]
    if (h0, w0) == (h, w):
        return image
    scale = max(h / h0, w / w0)
    nh, nw = (max(t, math.floor(v * scale + 0.5)) for v, t in ((h0, h), (w0, w)))
    if interpolation == "auto":
        flag = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    else:
        flag = cv2.INTER_LINEAR if interpolation == "linear" else cv2.INTER_AREA
    resized = cv2.resize(image, (nw, nh), interpolation=flag)
    if image.ndim == 3 and resized.ndim == 2:
        resized = resized[:, :, None]  # OpenCV drops a single channel
    top, left = (nh - h) // 2, (nw - w) // 2
    return np.ascontiguousarray(resized[top : top + h, left : left + w])


_DTYPES = (torch.float32, torch.float64)


def _check_gray(images: torch.Tensor) -> None:
    if not isinstance(images, torch.Tensor) or images.ndim != 3:
        shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
        raise ValueError(f"images must be a (B, H, W) tensor, got {shape}")
    if images.dtype not in _DTYPES:
        raise ValueError(f"images must be float32 or float64, got dtype {images.dtype}")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


# ----------------------------------------------------------------------------- backbone


class Gist(Backbone):
    """Gist backbone: images (B, C, H, W) in [0, 1] -> (B, D), equal to ``LMgist``.

    ``D = sum(orientations_per_scale) * number_blocks**2`` (512 by default). The
    value order, the quirks kept from the reference and the constant-image rule
    are described in the module docstring.

    Args:
        image_size: (H, W) the descriptor is computed at; ``prepare`` resizes to it
            (the papers use 48 x 64 and 128 x 40).
        orientations_per_scale: orientations for each scale, highest frequency first.
        number_blocks: blocks per side of the averaging grid.
        fc_prefilt: prefilter cut-off (frequency index on the padded square).
        boundary_extension: symmetric padding before the Gabor FFT (``LMgist``: 32).
        constant_image: ``"zeros"`` (constant images give an all-zero gist) or
            ``"nan"`` (all NaN, the reference's 0/0).
        gray: ``"mean"`` (channel mean, as ``LMgist``) or ``"bt601"`` (luma).
        resize_interpolation: ``prepare``'s OpenCV interpolation, see :func:`resize_crop`.

    Buffers: ``gabor`` (K, H + 2b, W + 2b) and ``prefilter_gaussian`` (n, n), float64
    in unshifted FFT order, plus non-persistent index and block-mean tables.
    """

    def __init__(
        self,
        *,
        image_size: Sequence[int] = (48, 64),
        orientations_per_scale: Sequence[int] = (8, 8, 8, 8),
        number_blocks: int = 4,
        fc_prefilt: float = 4.0,
        boundary_extension: int = 32,
        constant_image: str = "zeros",
        gray: str = "mean",
        resize_interpolation: str = "auto",
    ) -> None:
        super().__init__()
        size = tuple(int(v) for v in image_size)
        orients = tuple(int(v) for v in orientations_per_scale)
        if int(number_blocks) != number_blocks or number_blocks < 1:
            raise ValueError(f"number_blocks must be a positive int, got {number_blocks}")
        number_blocks = int(number_blocks)
        if len(size) != 2 or min(size) < number_blocks:
            raise ValueError(
                f"image_size must be (H, W) with H, W >= number_blocks ({number_blocks}), "
                f"got {tuple(image_size)}"
            )
        if not orients or min(orients) < 1:
            raise ValueError(
                f"orientations_per_scale must be a non-empty list of positive ints, "
                f"got {tuple(orientations_per_scale)}"
            )
        if not fc_prefilt > 0:
            raise ValueError(f"fc_prefilt must be > 0, got {fc_prefilt}")
        if int(boundary_extension) != boundary_extension or boundary_extension < 0:
            raise ValueError(f"boundary_extension must be an int >= 0, got {boundary_extension}")
        _check_choice("constant_image", constant_image, CONSTANT_IMAGE_RULES)
        _check_choice("gray", gray, GRAY_CONVERSIONS)
        _check_choice("resize_interpolation", resize_interpolation, RESIZE_INTERPOLATIONS)

        self.input_size = size
        self.orientations_per_scale = orients
        self.number_blocks = number_blocks
        self.fc_prefilt = float(fc_prefilt)
        self.boundary_extension = int(boundary_extension)
        self.constant_image = constant_image
        self.gray = gray
        self.resize_interpolation = resize_interpolation
        self.n_filters = sum(orients)
        self.out_dim = self.n_filters * number_blocks**2

        h, w = size
        be = self.boundary_extension
        self.register_buffer("gabor", create_gabor(orients, (h + 2 * be, w + 2 * be)))
        side = _prefilter_side(h, w)
        self.register_buffer("prefilter_gaussian", prefilter_kernel(side, self.fc_prefilt))
        self.register_buffer(
            "_prefilter_circulant", prefilter_circulant(side, self.fc_prefilt), persistent=False
        )
        rows, cols = _square_indices(h, w, None)
        self.register_buffer("_square_rows", rows, persistent=False)
        self.register_buffer("_square_cols", cols, persistent=False)
        self.register_buffer("_pad_rows", symmetric_indices(h, be, be), persistent=False)
        self.register_buffer("_pad_cols", symmetric_indices(w, be, be), persistent=False)
        self.register_buffer(
            "_pool_rows", _mean_matrix(h, number_blocks, torch.float64), persistent=False
        )
        self.register_buffer(
            "_pool_cols", _mean_matrix(w, number_blocks, torch.float64), persistent=False
        )

    def prepare(self, image: np.ndarray) -> np.ndarray:
        """``imresizecrop`` to ``input_size`` (see :func:`resize_crop`).

        Args:
            image: (H0, W0, 3) uint8 RGB (or (H0, W0) / (H0, W0, 1) gray).

        Returns:
            (H, W, 3) uint8 (channels as the input) with (H, W) = ``input_size``.
        """
        return resize_crop(image, self.input_size, self.resize_interpolation)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Gist of a batch.

        Args:
            images: (B, C, H, W) float in [0, 1], C = 3 (RGB) or 1 (gray),
                (H, W) = ``input_size``.

        Returns:
            (B, D) descriptors, dtype and device of ``images``.
        """
        is_4d = isinstance(images, torch.Tensor) and images.ndim == 4
        if not is_4d or images.shape[1] not in (1, 3):
            shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images)
            raise ValueError(f"images must be (B, C, H, W) with C in (1, 3), got {shape}")
        if images.dtype not in _DTYPES:
            raise ValueError(f"images must be float32 or float64 in [0, 1], got {images.dtype}")
        if self.gray == "mean":
            gray = images.mean(dim=1)  # (B, C, H, W) -> (B, H, W)
        else:
            gray = rgb_to_gray(images)[:, 0]  # (B, 1, H, W) -> (B, H, W)
        return self.forward_gray(gray * 255)

    def forward_gray(self, images: torch.Tensor) -> torch.Tensor:
        """Gist of (B, H, W) grayscale arrays in the reference convention ([0, 255]).

        This is ``LMgist`` from the stretch on; any scale works (the stretch
        removes it), the reference's inputs are [0, 255] doubles.

        Args:
            images: (B, H, W) float, (H, W) = ``input_size``.

        Returns:
            (B, D) descriptors, dtype and device of ``images``.
        """
        _check_gray(images)
        if tuple(images.shape[1:]) != self.input_size:
            raise ValueError(
                f"images must be (B, {self.input_size[0]}, {self.input_size[1]}), "
                f"got {tuple(images.shape)}"
            )
        x = stretch(images, constant_image=self.constant_image)
        x = _prefilter(x, self._prefilter_circulant.to(x), self._square_rows, self._square_cols)
        energy = _gabor_energy(
            x,
            self.gabor.to(x),
            self._pad_rows,
            self._pad_cols,
            self._pool_rows.to(x),
            self._pool_cols.to(x),
            self.boundary_extension,
        )
        return energy.transpose(-1, -2).flatten(1)  # (B, K, row, col) -> (B, K, col, row) -> (B, D)

    def config(self) -> dict:
        """JSON-able description of everything that changes the output."""
        return {
            "name": "gist",
            "image_size": list(self.input_size),
            "orientations_per_scale": list(self.orientations_per_scale),
            "number_blocks": self.number_blocks,
            "fc_prefilt": self.fc_prefilt,
            "boundary_extension": self.boundary_extension,
            "constant_image": self.constant_image,
            "gray": self.gray,
            "resize_interpolation": self.resize_interpolation,
        }
