"""HOUP: Histogram of Oriented Uniform Patterns (Fazl-Ersi & Tsotsos, IJRR 2012).

A holistic place descriptor made robust to illumination by working on local
orderings rather than intensities: the grayscale frame is filtered by a bank of
real (even, phase 0) Gabor filters at ``orientations`` angles, each response is
coded with Ojala's uniform local binary patterns, and the codes are counted in a
grid of blocks. With 6 orientations and 3 x 3 blocks a frame gives
``9 x 6 x 59 = 3186`` values; the paper then reduces each block to 70 values by
PCA and scales them to [0, 1], which :class:`~mspr_torch.features.block_pca.BlockPCA`
does on the reference (``conf/features/houp.yaml``).

1. **Gray levels.** The frame is quantised to 8-bit gray levels with integer BT.601
   weights, ``(299 R + 587 G + 114 B + 500) // 1000`` on the 0..255 channel values
   (the [0, 1] input times 255, rounded). Integer levels keep every later value exact.
2. **Gabor bank.** Filter n has ``theta = n pi / orientations`` and is OpenCV's
   ``getGaborKernel(ksize, sigma, theta, wavelength, aspect, psi=0)``:
   ``exp(-(x'^2 + aspect^2 y'^2) / (2 sigma^2)) cos(2 pi x' / wavelength)``,
   ``x' = x cos(theta) + y sin(theta)``, ``y' = -x sin(theta) + y cos(theta)``, x the
   column and y the row offset (rows downwards), so theta = 0 answers vertical
   stripes. :func:`gabor_kernels` gives these float kernels; the bank applied is
   ``round(kernel * 2**quantisation_bits)``. The paper gives neither wavelength,
   sigma nor aspect (it searched for them); ours were chosen on reference traverses
   only, see ``conf/features/houp.yaml`` and ``docs/houp.md``. Filtering is a
   cross-correlation (``conv2d``, as OpenCV's ``filter2D``) over a reflect-101 padded
   frame (OpenCV's default border), so the response has the frame's size.
3. **Exact responses.** Integer gray levels times integer taps sum to integers
   (below 2**24 for the defaults), which ``conv2d`` computes exactly whatever its
   summation order (:func:`gabor_responses`); rounding removes what an FFT or
   Winograd kernel may add. LBP compares neighbours with ``>=``, so a response
   rounding differently on another device would flip codes, most of all in flat
   regions where neighbours are equal; exact responses make the descriptor
   bit-identical on CPU and CUDA, for float32 and float64 inputs, at any batch size.
4. **Uniform LBP** (Ojala et al., PAMI 2002), 8 neighbours of the 3 x 3 square,
   bit p set when neighbour p >= the centre, p = 0..7 counter-clockwise from the
   right-hand neighbour (E, NE, N, NW, W, SW, S, SE), scikit-image's order. Bins
   follow scikit-image's ``method="nri_uniform"``: 0 = no neighbour set, 57 = all
   set, ``1 + (ones - 1) * 8 + rotation`` for the other 56 uniform patterns (at most
   two circular 0/1 transitions), 58 = every non-uniform pattern. Two differences
   from ``local_binary_pattern(P=8, R=1)``: its diagonal neighbours are bilinearly
   interpolated on the unit circle, ours are the square's corners; and it codes
   every pixel, taking neighbours outside the image as 0, while we code only pixels
   with all 8 neighbours inside (the border rows and columns are not counted). On
   the interior of images where interpolation keeps the corner's sign (e.g. any
   image ``f(row) + g(col)``) the two histograms are equal; see
   ``tests/features/test_houp.py``.
5. **Blocks.** Row edges ``int(i H / rows)`` and column edges ``int(j W / cols)``
   (as Gist's grid); each block's histogram counts its interior pixels, divided by
   their number, so each (block, filter) histogram sums to 1.
6. **Value order**: ``index = (block * orientations + filter) * 59 + bin``, blocks in
   row-major order (row block slowest): ``houp.view(B, rows * cols, orientations, 59)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from mspr_torch.features.base import Backbone
from mspr_torch.features.gist import block_edges

#: Bins of the uniform LBP histogram: 58 uniform patterns of 8 bits + 1 for the rest.
N_BINS = 59
#: (row, column) offset of neighbour p (bit p of a code): counter-clockwise from the right.
NEIGHBOUR_OFFSETS = ((0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1))
_DTYPES = (torch.float32, torch.float64)


def uniform_bins() -> torch.Tensor:
    """Bin of each 8-bit LBP code, scikit-image ``nri_uniform`` layout.

    Returns:
        (256,) int64 in [0, 58]: code -> bin (see the module docstring, step 4).
    """
    table = torch.empty(256, dtype=torch.int64)
    for code in range(256):
        bits = [(code >> p) & 1 for p in range(8)]
        changes = sum(bits[p] != bits[(p + 1) % 8] for p in range(8))
        ones = sum(bits)
        if changes > 2:
            table[code] = N_BINS - 1
        elif ones == 0:
            table[code] = 0
        elif ones == 8:
            table[code] = N_BINS - 2
        else:
            first_one, first_zero = bits.index(1), bits.index(0)
            rotation = ones - first_zero if first_one == 0 else 8 - first_one
            table[code] = 1 + (ones - 1) * 8 + rotation
    return table


def gabor_kernels(
    orientations: int, wavelength: float, sigma: float, aspect: float, half_size: int
) -> torch.Tensor:
    """Real Gabor kernels of phase 0, equal to OpenCV's ``getGaborKernel``.

    Args:
        orientations: number of filters; filter n has theta = n pi / orientations.
        wavelength: lambda, pixels per cycle of the cosine.
        sigma: standard deviation of the Gaussian envelope along x' (pixels).
        aspect: gamma, the envelope's spatial aspect ratio (sigma_y' = sigma / gamma).
        half_size: the kernels are (2 half_size + 1) square.

    Returns:
        (orientations, k, k) float64, ``[n, i, j]`` at row offset ``i - half_size`` and
        column offset ``j - half_size``; ``getGaborKernel((k, k), sigma, theta,
        wavelength, aspect, 0, cv2.CV_64F)`` (phase 0 makes its 180-degree flip moot).
    """
    offsets = torch.arange(-half_size, half_size + 1, dtype=torch.float64)
    y, x = offsets[:, None], offsets[None, :]  # (k, 1) rows, (1, k) columns
    kernels = []
    for n in range(orientations):
        theta = n * math.pi / orientations
        xr = x * math.cos(theta) + y * math.sin(theta)  # (k, k)
        yr = -x * math.sin(theta) + y * math.cos(theta)
        envelope = torch.exp(-(xr**2 + (aspect * yr) ** 2) / (2 * sigma**2))
        kernels.append(envelope * torch.cos(2 * math.pi * xr / wavelength))
    return torch.stack(kernels)  # (K, k, k)


def gray_levels(images: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) in [0, 1] -> (B, H, W) float32 integer gray levels 0..255.

    C = 3 uses the integer BT.601 weights of the module docstring; C = 1 is rounded.
    Every intermediate is an integer below 2**24, so float32 holds it exactly.
    """
    levels = images.to(torch.float32).mul(255).round_().clamp_(0, 255)  # [B,C,H,W]
    if levels.shape[1] == 1:
        return levels[:, 0]
    weights = levels.new_tensor([299.0, 587.0, 114.0])
    total = torch.einsum("bchw,c->bhw", levels, weights).add_(500)  # [B,H,W]
    # float32 division is correctly rounded and the spacing near 256 is far below
    # 1/1000, so floor gives the integer quotient
    return total.div_(1000).floor_()


def gabor_responses(gray: torch.Tensor, bank: torch.Tensor) -> torch.Tensor:
    """Cross-correlation (``conv2d``) with an integer bank over a reflect-101 padded frame.

    The exact result is an integer (module docstring, step 3). On the CPU it is
    computed in float32 when every partial sum stays below 2**24 (exact in any
    summation order; about twice as fast as float64 here); on CUDA always in float64,
    because cuDNN may pick FFT or Winograd kernels, or TF32, whose float32 error could
    reach 0.5. The rounding then removes any such error.

    Args:
        gray: (B, H, W) integer gray levels 0..255 (float).
        bank: (K, k, k) integer taps (float), k odd and k // 2 < H, W.

    Returns:
        (B, K, H, W) exact integers, float32 or float64.
    """
    half = bank.shape[-1] // 2
    largest = 255 * float(bank.abs().sum(dim=(1, 2)).max())
    exact32 = gray.device.type == "cpu" and largest < 2**24
    dtype = torch.float32 if exact32 else torch.float64
    x = F.pad(gray.to(dtype)[:, None], (half, half, half, half), mode="reflect")  # [B,1,H+2h,W+2h]
    return F.conv2d(x, bank.to(dtype)[:, None]).round_()  # [B,K,H,W]


def lbp_codes(responses: torch.Tensor) -> torch.Tensor:
    """8-bit LBP codes of every pixel with all 8 neighbours inside the image.

    Args:
        responses: (..., H, W) real or integer values, H, W >= 3.

    Returns:
        (..., H - 2, W - 2) uint8 codes; bit p is set when neighbour p
        (:data:`NEIGHBOUR_OFFSETS`) is >= the centre.
    """
    h, w = responses.shape[-2:]
    centre = responses[..., 1 : h - 1, 1 : w - 1]
    code = torch.zeros(centre.shape, dtype=torch.uint8, device=responses.device)
    bit = torch.empty(centre.shape, dtype=torch.bool, device=responses.device)
    for p, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
        torch.ge(responses[..., 1 + dr : h - 1 + dr, 1 + dc : w - 1 + dc], centre, out=bit)
        code.add_(bit.view(torch.uint8), alpha=1 << p)
    return code


class HOUP(Backbone):
    """HOUP backbone: images (B, C, H, W) in [0, 1] -> (B, D) block histograms.

    ``D = rows * cols * orientations * 59`` (3186 by default); layout, border and
    the exactness argument in the module docstring. ``prepare`` shrinks frames to
    ``image_size`` with INTER_AREA (the aspect ratio is not kept, as for pixels).

    Args:
        image_size: (H, W) working size (the papers' 48 x 64 by default).
        blocks: (rows, cols) of the histogram grid, or one int for a square grid.
        orientations: Gabor filters, theta = n pi / orientations.
        wavelength: lambda of the Gabor cosine, pixels per cycle.
        sigma: Gaussian envelope sigma along the wave (pixels).
        aspect: gamma, envelope aspect ratio (sigma across the wave = sigma / gamma).
        half_size: kernel half width; None = ceil(3 sigma / min(aspect, 1)).
        quantisation_bits: the bank applied is ``round(kernel * 2**bits)``.

    Buffers: ``gabor`` (K, k, k) float64 integer taps; non-persistent ``_bins`` (256,)
    code -> bin, ``_slots`` (K, H - 2, W - 2) histogram offset of each coded pixel's
    (block, filter) and ``_block_pixels`` (rows * cols,) coded pixels per block.
    """

    def __init__(
        self,
        *,
        image_size: Sequence[int] = (48, 64),
        blocks: int | Sequence[int] = (3, 3),
        orientations: int = 6,
        wavelength: float = 4.0,
        sigma: float = 0.75,
        aspect: float = 0.5,
        half_size: int | None = None,
        quantisation_bits: int = 10,
    ) -> None:
        super().__init__()
        size = tuple(int(v) for v in image_size)
        grid = (int(blocks), int(blocks)) if isinstance(blocks, int) else tuple(int(v) for v in blocks)
        if len(size) != 2 or min(size) < 3:
            raise ValueError(f"image_size must be (H, W) with H, W >= 3, got {tuple(image_size)}")
        if len(grid) != 2 or min(grid) < 1:
            raise ValueError(f"blocks must be (rows, cols) of positive ints or one int, got {blocks}")
        if int(orientations) != orientations or orientations < 1:
            raise ValueError(f"orientations must be a positive int, got {orientations}")
        for name, value in (("wavelength", wavelength), ("sigma", sigma), ("aspect", aspect)):
            if not float(value) > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if half_size is None:
            half_size = math.ceil(3 * sigma / min(aspect, 1.0))
        if int(half_size) != half_size or half_size < 1:
            raise ValueError(f"half_size must be a positive int or None, got {half_size}")
        half_size = int(half_size)
        if half_size >= min(size):
            raise ValueError(
                f"the Gabor kernel (half_size {half_size}) must be smaller than the image "
                f"{size[0]} x {size[1]} (reflect padding); use a larger image_size or a smaller sigma"
            )
        if not 0 <= int(quantisation_bits) <= 20:
            raise ValueError(f"quantisation_bits must be an int in [0, 20], got {quantisation_bits}")

        self.input_size = size
        self.blocks = grid
        self.orientations = int(orientations)
        self.wavelength, self.sigma, self.aspect = float(wavelength), float(sigma), float(aspect)
        self.half_size = half_size
        self.quantisation_bits = int(quantisation_bits)
        self.out_dim = grid[0] * grid[1] * self.orientations * N_BINS

        kernels = gabor_kernels(self.orientations, self.wavelength, self.sigma, self.aspect, half_size)
        bank = torch.round(kernels * 2.0**self.quantisation_bits)
        # responses are held as int32 for the comparisons: bound them
        largest = 255 * float(bank.abs().sum(dim=(1, 2)).max())
        if largest >= 2**31:
            raise ValueError(
                f"quantisation_bits={quantisation_bits} lets Gabor responses reach {largest:.3g}, "
                f"beyond int32 (2**31); use fewer bits"
            )
        self.register_buffer("gabor", bank)
        block_of, pixels = _block_map(size, grid)
        n_blocks, k = grid[0] * grid[1], self.orientations
        # histogram slot of (block, filter) for every coded pixel, before the bin is added
        slots = (block_of[None] * k + torch.arange(k).view(k, 1, 1)) * N_BINS  # [K,H-2,W-2]
        self.register_buffer("_bins", uniform_bins().to(torch.int32), persistent=False)
        self.register_buffer("_slots", slots.to(torch.int32), persistent=False)
        self.register_buffer("_block_pixels", pixels, persistent=False)
        self.n_blocks = n_blocks

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """HOUP of a batch.

        Args:
            images: (B, C, H, W) float in [0, 1], C = 3 (RGB) or 1 (gray),
                (H, W) = ``input_size``.

        Returns:
            (B, D) block histograms (each (block, filter) sums to 1), dtype and
            device of ``images``.
        """
        h, w = self.input_size
        ok = isinstance(images, torch.Tensor) and images.ndim == 4
        if not ok or images.shape[1] not in (1, 3) or tuple(images.shape[-2:]) != (h, w):
            shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
            raise ValueError(f"images must be (B, C, {h}, {w}) with C in (1, 3), got {shape}")
        if images.dtype not in _DTYPES:
            raise ValueError(f"images must be float32 or float64 in [0, 1], got dtype {images.dtype}")
        responses = gabor_responses(gray_levels(images), self.gabor)
        return self.histograms(responses.to(torch.int32)).to(images.dtype)

    def histograms(self, responses: torch.Tensor) -> torch.Tensor:
        """Block histograms of the uniform LBP codes of filter responses.

        Args:
            responses: (B, K, H, W) real or integer, K = ``orientations``,
                (H, W) = ``input_size``.

        Returns:
            (B, D) float64, ``index = (block * K + filter) * 59 + bin``.
        """
        b = responses.shape[0]
        per_image = self.n_blocks * self.orientations * N_BINS
        index = self._bins[lbp_codes(responses).int()]  # [B,K,H-2,W-2] bins
        index += self._slots
        index += (torch.arange(b, dtype=torch.int32, device=index.device) * per_image).view(b, 1, 1, 1)
        counts = torch.bincount(index.flatten(), minlength=b * per_image).to(torch.float64)
        counts = counts.view(b, self.n_blocks, self.orientations * N_BINS)  # [B,blocks,K*59]
        return (counts / self._block_pixels.to(counts).view(1, -1, 1)).flatten(1)

    def config(self) -> dict:
        """JSON-able description of everything that changes the output (cache key)."""
        return {
            "name": "houp",
            "image_size": list(self.input_size),
            "blocks": list(self.blocks),
            "orientations": self.orientations,
            "wavelength": self.wavelength,
            "sigma": self.sigma,
            "aspect": self.aspect,
            "half_size": self.half_size,
            "quantisation_bits": self.quantisation_bits,
            "interpolation": int(self.interpolation),
        }


def _block_map(size: tuple[int, int], grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Block of every coded (interior) pixel and the number of coded pixels per block.

    Raises:
        ValueError: a block holds no interior pixel (the image is too small for the grid).
    """
    (h, w), (rows, cols) = size, grid
    inner_rows = torch.tensor(block_edges(h, rows)[1:-1])
    inner_cols = torch.tensor(block_edges(w, cols)[1:-1])
    row_block = torch.bucketize(torch.arange(1, h - 1), inner_rows, right=True)  # (H-2,)
    col_block = torch.bucketize(torch.arange(1, w - 1), inner_cols, right=True)  # (W-2,)
    block_of = row_block[:, None] * cols + col_block[None, :]  # (H-2, W-2)
    pixels = torch.bincount(block_of.flatten(), minlength=rows * cols)
    if h - 2 < rows or w - 2 < cols or bool((pixels == 0).any()):
        raise ValueError(
            f"image_size {h} x {w} is too small for a {rows} x {cols} block grid: every block needs "
            f"interior pixels (the border row and column are not coded); need H >= {rows + 2} "
            f"and W >= {cols + 2} at least"
        )
    return block_of, pixels
