"""SeqSLAM (Milford & Wyeth, ICRA 2012) as in Suenderhauf's OpenSeqSLAM, batched in torch.

The pipeline, with OpenSeqSLAM's defaults:

1. preprocessing (:func:`seqslam_preprocess`): grayscale, downsample to 64 x 32,
   patch normalisation over 8 x 8 patches;
2. difference matrix (:func:`sad_difference_matrix`): mean absolute difference
   between every query and every reference image, ``(Q, R)``;
3. local contrast enhancement (:func:`enhance_contrast`): each entry is normalised
   by the mean and standard deviation of a window of 10 (+1) reference frames
   around it, then the whole matrix is shifted so that its minimum is 0;
4. trajectory search (:func:`trajectory_search`): for every query frame, every
   reference start and every velocity in 0.8..1.2 (step 0.1), the enhanced
   differences are summed along the straight line through ``ds + 1`` query frames;
   the best start is the match, and the ratio of its score to the best score at
   least ``uniqueness_window / 2 + 1`` starts away is its uniqueness (lower = more
   distinctive), OpenSeqSLAM's confidence.

Orientation follows the project: rows are query frames, columns reference frames
(OpenSeqSLAM stores the transpose: reference rows, query columns). Contrast
enhancement runs along the reference axis, as OpenSeqSLAM's does.

Everything after preprocessing is pure torch and runs on the device of its input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from mspr_torch.data.route import Route
from mspr_torch.features.pixels import patch_normalise
from mspr_torch.match import Match

WindowMode = Literal["centered", "end"]
ConfidenceMode = Literal["uniqueness", "score"]
_WINDOW_MODES = ("centered", "end")
_CONFIDENCE_MODES = ("uniqueness", "score")
# floor(t * v) with v = 0.9, 1.1, ... must not fall one short on a product that is
# an integer in exact arithmetic (e.g. 10 * 0.7 in binary floating point).
_FLOOR_EPS = 1e-9
# Per-chunk working-set size (elements) of the batched steps; keeps peak memory
# near 64 MiB in float32 whatever Q and R are.
_CHUNK_ELEMENTS = 1 << 24


# --------------------------------------------------------------------------- preprocessing


def seqslam_preprocess(
    images: np.ndarray, image_size: tuple[int, int] = (32, 64), patch_size: int = 8
) -> torch.Tensor:
    """OpenSeqSLAM's image preprocessing: grayscale, downsample, patch-normalise.

    Follows OpenSeqSLAM (``doPreprocessing.m``, ``patchNormalize.m`` with
    ``normalization.mode = 1``): the grayscale uint8 image is resized to
    ``image_size``, then every ``patch_size`` x ``patch_size`` patch ``p`` becomes
    ``127 + round((p - mean(p)) / std(p))`` (sample std), stored as uint8, i.e.
    rounded to integers and clipped to [0, 255].

    :class:`~mspr_torch.features.pixels.PixelsBackbone` with ``patch_size=8`` is the
    unquantised variant (float z-scores, resized before the grayscale conversion);
    this function keeps OpenSeqSLAM's integer levels so that the baseline is the
    published one. Two documented departures from the MATLAB code:

    * resizing uses OpenCV's ``INTER_AREA``: MATLAB's ``imresize(..., 'lanczos3')``
      antialiases when it shrinks (its kernel is widened by the scale factor),
      which for large factors (540 x 960 -> 32 x 64) is close to area averaging,
      while OpenCV's Lanczos does not antialias;
    * a constant patch (std = 0) becomes 127, the value of a zero-normalised patch;
      MATLAB computes NaN there and casting to uint8 turns it into 0.

    Args:
        images: (N, H, W, 3) uint8 RGB, or (N, H, W) uint8 grayscale.
        image_size: (h, w) after downsampling; OpenSeqSLAM's default is (32, 64).
        patch_size: side of the normalisation patches; must divide h and w.

    Returns:
        (N, h * w) float32 tensor (values are integers in [0, 255]), row-major pixels.
    """
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim not in (3, 4) or (
        images.ndim == 4 and images.shape[-1] != 3
    ):
        raise ValueError(
            f"images must be (N, H, W, 3) uint8 RGB or (N, H, W) uint8 gray, "
            f"got {images.shape} {images.dtype}"
        )
    h, w = _check_image_size(image_size, patch_size)
    out = np.empty((images.shape[0], h, w), dtype=np.uint8)
    for i, img in enumerate(images):
        out[i] = _downsample_gray(img, h, w)
    return _quantised_patches(out, patch_size)


def _check_image_size(image_size: Sequence[int], patch_size: int) -> tuple[int, int]:
    if len(image_size) != 2 or min(image_size) < 1:
        raise ValueError(f"image_size must be (height, width) > 0, got {image_size}")
    h, w = int(image_size[0]), int(image_size[1])
    if patch_size < 2 or h % patch_size or w % patch_size:
        raise ValueError(
            f"patch_size must be >= 2 and divide image_size {h} x {w}, got {patch_size}"
        )
    return h, w


def _downsample_gray(image: np.ndarray, h: int, w: int) -> np.ndarray:
    """One (H, W, 3) RGB or (H, W) gray uint8 frame -> (h, w) gray uint8."""
    if image.ndim == 3:
        # MATLAB rgb2gray weights, rounded to uint8 like MATLAB's cast.
        gray = image.astype(np.float64) @ np.array([0.2989, 0.5870, 0.1140])
        image = np.clip(np.round(gray), 0, 255).astype(np.uint8)
    if image.shape == (h, w):
        return image
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)


def _quantised_patches(gray: np.ndarray, patch_size: int) -> torch.Tensor:
    """(N, h, w) uint8 -> (N, h * w) float32, OpenSeqSLAM's patch normalisation (mode 1).

    The z-scores of :func:`~mspr_torch.features.pixels.patch_normalise` in float64
    (the uint8 patch sums are exact; a non-constant patch has std >= 1 / patch_size,
    far above its constant-patch threshold), stored as ``127 + round(z)`` in [0, 255].
    """
    n, h, w = gray.shape
    x = torch.from_numpy(gray).double()[:, None]  # [N, h, w] -> [N, 1, h, w]
    z = patch_normalise(x, patch_size, statistics="torch")
    # MATLAB rounds half away from zero; torch.round rounds half to even.
    z = torch.sign(z) * torch.floor(z.abs() + 0.5)
    normed = (127.0 + z).clamp(0.0, 255.0)
    return normed.reshape(n, h * w).float()  # [N, 1, h, w] -> [N, h*w], row-major pixels


def preprocess_route(
    route: Route, image_size: tuple[int, int] = (32, 64), patch_size: int = 8
) -> torch.Tensor:
    """:func:`seqslam_preprocess` over every frame of a route, one frame decoded at a time.

    Returns:
        (N, h * w) float32 tensor on the CPU.
    """
    h, w = _check_image_size(image_size, patch_size)
    gray = np.empty((len(route), h, w), dtype=np.uint8)
    for i, img in enumerate(route.iter_images()):
        gray[i] = _downsample_gray(img, h, w)
    return _quantised_patches(gray, patch_size)


# --------------------------------------------------------------------------- difference matrix


def sad_difference_matrix(query: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference between every query and every reference vector.

    OpenSeqSLAM's sum of absolute differences divided by a constant (here the
    vector length D; OpenSeqSLAM divides by the number of reference images).
    The constant does not change anything downstream: contrast enhancement is
    invariant to it.

    Preprocessed images hold a few integer levels (``127 + round(z)``, 17 at most
    for 8-pixel patches); on the CPU such inputs go through
    :func:`integer_sad_matrix`, exact and several times faster than ``cdist``.

    Args:
        query: (Q, D) query vectors (preprocessed images).
        ref: (R, D) reference vectors.

    Returns:
        (Q, R) differences, lower = more similar; dtype and device of ``query``.
    """
    if query.ndim != 2 or ref.ndim != 2 or query.shape[1] != ref.shape[1]:
        raise ValueError(
            f"query and ref must be (Q, D) and (R, D) with the same D, got "
            f"{tuple(query.shape)} and {tuple(ref.shape)}"
        )
    ref = ref.to(device=query.device, dtype=query.dtype)
    n_q, d = query.shape
    if query.device.type == "cpu" and query.numel() and ref.numel():
        levels = _integer_levels(query, ref)
        if levels is not None:
            try:
                sad = integer_sad_matrix(query, ref, *levels)
            except (RuntimeError, NotImplementedError):  # a build without CPU _int_mm
                pass
            else:
                return sad.to(query.dtype).div_(d)
    out = query.new_empty((n_q, ref.shape[0]))
    chunk = max(1, _CHUNK_ELEMENTS // max(1, ref.shape[0] * 8))
    for a in range(0, n_q, chunk):
        out[a : a + chunk] = torch.cdist(query[a : a + chunk], ref, p=1.0)
    return out.div_(d)


# More levels than this and the thermometer code costs more than cdist saves.
_MAX_SAD_LEVELS = 32
# Bytes of one block's int8 code (64 MiB: 2,048 rows of 2,048 pixels x 16 levels).
_SAD_CODE_BYTES = 1 << 26


def _integer_levels(query: torch.Tensor, ref: torch.Tensor) -> tuple[int, int] | None:
    """(lowest value, number of steps) when every value is an integer in a narrow range."""
    lo = float(torch.minimum(query.min(), ref.min()))
    hi = float(torch.maximum(query.max(), ref.max()))
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo > _MAX_SAD_LEVELS:
        return None
    if not (torch.equal(query, query.round()) and torch.equal(ref, ref.round())):
        return None
    return int(lo), int(hi - lo)


def _thermometer(x: torch.Tensor, lo: int, steps: int) -> torch.Tensor:
    """(N, D) integer values in [lo, lo + steps] -> (N, D * steps) int8 unary code.

    Bit t of value v is [v - lo > t], so |u - v| is the number of bits that differ.
    """
    shifted = (x - lo).to(torch.int16)  # [N, D]
    thresholds = torch.arange(steps, dtype=torch.int16)
    return (shifted[:, :, None] > thresholds).to(torch.int8).reshape(x.shape[0], -1)


def integer_sad_matrix(
    query: torch.Tensor, ref: torch.Tensor, lo: int, steps: int
) -> torch.Tensor:
    """Sums of absolute differences of integer vectors as int8 matrix products (CPU).

    With the thermometer code b(v) of :func:`_thermometer`,
    ``sum_d |q_d - r_d| = sum(q - lo) + sum(r - lo) - 2 <b(q), b(r)>``, and the inner
    products are one ``torch._int_mm`` (int8 in, int32 out: exact) per block.

    Args:
        query: (Q, D) integer-valued vectors in [lo, lo + steps].
        ref: (R, D) the same for the reference.
        lo: lowest value.
        steps: highest minus lowest value.

    Returns:
        (Q, R) int32 sums of absolute differences.
    """
    n_q, d = query.shape
    n_r = ref.shape[0]
    out = torch.empty((n_q, n_r), dtype=torch.int32)
    if steps == 0:
        return out.zero_()
    # _int_mm wants both sides with at least 17 rows and k a multiple of 8: pad
    # the code with zero bits and tiny blocks with zero rows (sliced off after).
    width = d * steps
    pad = (-width) % 8
    block = max(32, _SAD_CODE_BYTES // max(1, width + pad))
    q_mass = (query - lo).sum(dim=1, dtype=torch.float64).to(torch.int32)  # [Q]
    r_mass = (ref - lo).sum(dim=1, dtype=torch.float64).to(torch.int32)  # [R]

    def code(x: torch.Tensor) -> torch.Tensor:
        bits = _thermometer(x, lo, steps)
        rows = max(0, 17 - bits.shape[0])
        return F.pad(bits, (0, pad, 0, rows)) if pad or rows else bits

    for b in range(0, n_r, block):
        r_bits = code(ref[b : b + block]).t()  # [D*steps(+pad), Rb]
        rb = min(block, n_r - b)
        for a in range(0, n_q, block):
            qa = min(block, n_q - a)
            dots = torch._int_mm(code(query[a : a + block]), r_bits)[:qa, :rb]
            out[a : a + qa, b : b + rb] = (
                q_mass[a : a + qa, None] + r_mass[None, b : b + rb] - 2 * dots
            )
    return out


# --------------------------------------------------------------------------- contrast enhancement


def enhance_contrast(diff: torch.Tensor, window: int = 10) -> torch.Tensor:
    """OpenSeqSLAM's local contrast enhancement along the reference axis.

    Entry (q, r) becomes ``(D[q, r] - mean) / std`` over ``D[q, r - window/2 :
    r + window/2 + 1]`` (the window is cut at the ends of the route; sample std),
    then the whole matrix is shifted so that its minimum is 0
    (``doContrastEnhancement.m``). Where that std is 0 the entry is 0 (MATLAB
    would give NaN or inf).

    Args:
        diff: (Q, R) difference matrix, lower = more similar; R >= 2.
        window: contrast window in frames (OpenSeqSLAM's ``contrastEnhancement.R``);
            ``window // 2`` frames are taken on each side.

    Returns:
        (Q, R) enhanced differences, >= 0; dtype and device of ``diff``.
    """
    if diff.ndim != 2 or diff.shape[1] < 2:
        raise ValueError(f"diff must be (Q, R) with R >= 2, got {tuple(diff.shape)}")
    if window < 2:
        raise ValueError(f"window must be >= 2 frames, got {window}")
    n_q, n_r = diff.shape
    half = window // 2
    device = diff.device
    cols = torch.arange(n_r, device=device)
    lo = (cols - half).clamp_min(0)  # (R,) first column of each window
    hi = (cols + half).clamp_max(n_r - 1) + 1  # (R,) one past its last column
    # Window sums from prefix sums, in float64 on row-centred values so that the
    # one-pass variance sum(x^2) - sum(x)^2 / n keeps full float32 accuracy.
    acc_dtype = torch.float64 if device.type != "mps" else torch.float32
    count = (hi - lo).to(acc_dtype)  # (R,)
    out = torch.empty_like(diff)
    chunk = max(1, _CHUNK_ELEMENTS // (n_r * 4))
    for a in range(0, n_q, chunk):
        x = diff[a : a + chunk].to(acc_dtype)
        x = x - x.mean(dim=1, keepdim=True)
        s1 = _window_sums(x, half)  # (Qc, R)
        s2 = _window_sums(x * x, half)
        mean = s1 / count
        var = ((s2 - s1 * mean) / (count - 1)).clamp_min(0.0)
        # A constant window leaves rounding noise of about 1e-16 * mean square.
        var = torch.where(var > 1e-12 * s2 / count, var, torch.zeros_like(var))
        std = var.sqrt()
        z = (x - mean) / torch.where(std > 0, std, torch.ones_like(std))
        out[a : a + chunk] = torch.where(std > 0, z, torch.zeros_like(z)).to(diff.dtype)
    return out.sub_(out.min())


def _window_sums(x: torch.Tensor, half: int) -> torch.Tensor:
    """(Qc, R) -> (Qc, R): sum of x[:, r - half : r + half + 1], the window cut at the ends."""
    prefix = F.pad(x.cumsum(dim=1), (1, 0))  # (Qc, R + 1), prefix[:, j] = sum of x[:, :j]
    # Repeat the first and last prefix sums so that shifted slices clamp at the ends:
    # [Qc, R + 1] -> [Qc, R + 1 + 2 * half]
    prefix = F.pad(prefix[None], (half, half), mode="replicate")[0]
    n_r = x.shape[1]
    return prefix[:, 2 * half + 1 : 2 * half + 1 + n_r] - prefix[:, :n_r]


# --------------------------------------------------------------------------- trajectory search


@dataclass(frozen=True)
class TrajectorySearch:
    """Result of :func:`trajectory_search`, one row per query frame.

    Attributes:
        index: (Q,) long, reference frame matched to each query frame (``"centered"``:
            best start + ds/2, as OpenSeqSLAM; ``"end"``: the last frame of the best
            trajectory); -1 where the query frame has no full window or no
            trajectory stays inside the reference route.
        score: (Q,) best trajectory score (sum of enhanced differences along it); +inf
            where no answer.
        uniqueness: (Q,) best score / best score of the starts more than
            ``uniqueness_window // 2`` away from the best start (OpenSeqSLAM's
            match confidence; lower = more distinctive); 0 when no start outside
            that window has a finite score; +inf where no answer.
        velocity: (Q,) velocity of the best trajectory; NaN where no answer.
        ranked: (Q, K) long or None, the reference frames of the K best starts in
            order; -1 padded.
    """

    index: torch.Tensor
    score: torch.Tensor
    uniqueness: torch.Tensor
    velocity: torch.Tensor
    ranked: torch.Tensor | None = None


def make_velocities(v_min: float = 0.8, v_max: float = 1.2, v_step: float = 0.1) -> list[float]:
    """Velocities ``v_min, v_min + v_step, ..., v_max`` (inclusive, rounded to 1e-9).

    Raises:
        ValueError: v_min <= 0, v_max < v_min, or v_step <= 0.
    """
    if v_min <= 0 or v_max < v_min or v_step <= 0:
        raise ValueError(
            f"velocities need 0 < v_min <= v_max and v_step > 0, got v_min={v_min}, "
            f"v_max={v_max}, v_step={v_step}"
        )
    n = int(math.floor((v_max - v_min) / v_step + 1e-6)) + 1
    return [round(v_min + i * v_step, 9) for i in range(n)]


def trajectory_offsets(ds: int, velocities: Sequence[float]) -> torch.Tensor:
    """Reference offset of each trajectory step: ``floor(t * v)`` for t = 0..ds.

    Returns:
        (V, ds + 1) long, on the CPU.
    """
    return torch.tensor(
        [[math.floor(t * v + _FLOOR_EPS) for t in range(ds + 1)] for v in velocities],
        dtype=torch.long,
    )


def query_anchor(ds: int, window: WindowMode) -> int:
    """Position, within the ``ds + 1`` query frames of a trajectory, of the frame it answers.

    ``"centered"`` (OpenSeqSLAM's code): ``ds / 2``, the window runs from q - ds/2 to
    q + ds/2. ``"end"`` (the paper): ``ds``, the window runs from q - ds to q.
    """
    if window not in _WINDOW_MODES:
        raise ValueError(f"window must be one of {_WINDOW_MODES}, got {window!r}")
    if window == "centered":
        if ds % 2:
            raise ValueError(
                f"ds must be even for window='centered' (ds/2 frames each side), got {ds}"
            )
        return ds // 2
    return ds


def trajectory_search(
    diff_enhanced: torch.Tensor,
    ds: int = 10,
    velocities: Sequence[float] = (0.8, 0.9, 1.0, 1.1, 1.2),
    window: WindowMode = "centered",
    *,
    uniqueness_window: int = 10,
    top_k: int | None = None,
) -> TrajectorySearch:
    """SeqSLAM's trajectory search over all reference starts and velocities.

    For query frame q with anchor a (:func:`query_anchor`), start s and velocity v,
    the score is ``sum_{t=0..ds} DD[q - a + t, s + floor(t * v)]``; a trajectory that
    leaves the reference route scores +inf (OpenSeqSLAM's row of infs). Each start
    keeps its best velocity; the best start gives the match. OpenSeqSLAM's code
    (``doFindMatches.m``) centres the query window on q (``window="centered"``,
    the default); the paper (Milford & Wyeth 2012) ends it at q (``window="end"``).
    The reported reference frame is ``s + ds/2`` for ``"centered"`` (exactly
    OpenSeqSLAM) and the trajectory's last frame ``s + floor(ds * v)`` for
    ``"end"``. Query frames without a full window get no answer.

    Vectorised over all starts and all query frames of a chunk: for each velocity
    and step, the shifted block of ``DD`` that every trajectory reads is added in
    one operation (a Python loop of ``V * (ds + 1)`` tensor additions per chunk).

    Args:
        diff_enhanced: (Q, R) contrast-enhanced differences (:func:`enhance_contrast`),
            lower = more similar.
        ds: trajectory length; the trajectory spans ds + 1 query frames.
        velocities: reference frames advanced per query frame, e.g. :func:`make_velocities`.
        window: ``"centered"`` or ``"end"``, see above.
        uniqueness_window: starts within ``uniqueness_window // 2`` of the best start
            are left out of the second-best score (OpenSeqSLAM's ``Rwindow``).
        top_k: also return the reference frames of the ``top_k`` best starts.

    Returns:
        :class:`TrajectorySearch` with (Q,) index, score, uniqueness, velocity and
        optional (Q, top_k) ranked.
    """
    if diff_enhanced.ndim != 2:
        raise ValueError(f"diff_enhanced must be (Q, R), got {tuple(diff_enhanced.shape)}")
    if ds < 1:
        raise ValueError(f"ds must be >= 1, got {ds}")
    if len(velocities) == 0:
        raise ValueError("velocities must not be empty")
    if uniqueness_window < 0:
        raise ValueError(f"uniqueness_window must be >= 0, got {uniqueness_window}")
    if top_k is not None and top_k < 1:
        raise ValueError(f"top_k must be >= 1 or None, got {top_k}")
    anchor = query_anchor(ds, window)
    dd = diff_enhanced
    device, dtype = dd.device, dd.dtype
    n_q, n_r = dd.shape
    n_t = ds + 1
    offsets = trajectory_offsets(ds, velocities).to(device)  # (V, T)
    n_v = offsets.shape[0]
    vel = torch.tensor(list(velocities), dtype=torch.float64, device=device)
    # Columns past the route are +inf, so trajectories that leave it score +inf.
    max_off = int(offsets.max())
    dd_pad = F.pad(dd, (0, max_off + 1), value=math.inf)  # (Q, R + max_off + 1)
    starts = torch.arange(n_r, device=device)
    offsets_list = offsets.tolist()

    index = torch.full((n_q,), -1, dtype=torch.long, device=device)
    score = torch.full((n_q,), math.inf, dtype=dtype, device=device)
    uniq = torch.full((n_q,), math.inf, dtype=dtype, device=device)
    velocity = torch.full((n_q,), math.nan, dtype=torch.float64, device=device)
    k = None if top_k is None else min(top_k, n_r)
    ranked = (
        None if top_k is None else torch.full((n_q, top_k), -1, dtype=torch.long, device=device)
    )
    first, last = anchor, n_q - 1 - (ds - anchor)  # query frames with a full window
    if last < first:
        return TrajectorySearch(index, score, uniq, velocity, ranked)

    chunk = max(1, _CHUNK_ELEMENTS // (2 * n_v * n_r))
    half_u = uniqueness_window // 2
    for a in range(first, last + 1, chunk):
        b = min(a + chunk, last + 1)
        qs = torch.arange(a, b, device=device)  # anchors of this chunk
        # acc[v, q, s] = sum_t DD[q - anchor + t, s + off[v, t]]: for one (v, t) the term
        # is a shifted block of DD, so every start and every query frame of the chunk
        # is added at once (same values as gathering each trajectory, without the
        # index tensors).
        acc = torch.zeros((n_v, b - a, n_r), dtype=dtype, device=device)  # [V, Qc, R]
        for v, offs in enumerate(offsets_list):
            for t, off in enumerate(offs):
                acc[v] += dd_pad[a - anchor + t : b - anchor + t, off : off + n_r]
        start_score, best_v = acc.min(dim=0)  # (Qc, R): best velocity per start
        best, best_s = start_score.min(dim=1)  # (Qc,), first minimum as MATLAB's min
        near = (starts[None, :] - best_s[:, None]).abs() <= half_u  # (Qc, R)
        second = start_score.masked_fill(near, math.inf).min(dim=1).values
        ratio = best / second
        ratio = torch.where(second == 0, torch.ones_like(ratio), ratio)  # 0/0 -> not unique
        v_best = best_v.gather(1, best_s[:, None]).squeeze(1)
        ok = torch.isfinite(best)
        ref = _reported_frame(best_s, v_best, offsets, anchor, window, n_r)
        index[qs] = torch.where(ok, ref, -1)
        score[qs] = best
        uniq[qs] = torch.where(ok, ratio, math.inf)
        velocity[qs] = torch.where(ok, vel[v_best], math.nan)
        if ranked is not None:
            top_score, top_s = start_score.topk(k, dim=1, largest=False)  # (Qc, K)
            top_v = best_v.gather(1, top_s)
            top_ref = _reported_frame(top_s, top_v, offsets, anchor, window, n_r)
            ranked[qs, :k] = torch.where(torch.isfinite(top_score), top_ref, -1)
    return TrajectorySearch(index, score, uniq, velocity, ranked)


def _reported_frame(
    start: torch.Tensor,
    v_index: torch.Tensor,
    offsets: torch.Tensor,
    anchor: int,
    window: str,
    n_ref: int,
) -> torch.Tensor:
    """Reference frame a trajectory (start, velocity index) assigns to its anchor query frame."""
    if window == "centered":
        # Inside the route whenever floor(ds * v_min) >= ds / 2, i.e. v_min >= 0.5;
        # clamped for slower velocities, whose trajectories can end before s + ds/2.
        return (start + anchor).clamp_max(offsets.new_tensor(n_ref - 1))
    return start + offsets[v_index, -1]


# --------------------------------------------------------------------------- module


class SeqSLAM:
    """SeqSLAM baseline with OpenSeqSLAM's defaults; see the module docstring.

    Args:
        image_size: (h, w) after downsampling (OpenSeqSLAM: 32 x 64).
        patch_size: patch-normalisation side (8).
        ds: trajectory length in frames (10); the trajectory spans ds + 1 query frames.
        v_min, v_max, v_step: velocities searched (0.8..1.2, step 0.1).
        contrast_window: local contrast-enhancement window in reference frames (10).
        uniqueness_window: starts around the best left out of the second best (10).
        window: ``"centered"`` (OpenSeqSLAM's code, default) or ``"end"`` (the paper).
        confidence: the cost in the returned :class:`Match`: ``"uniqueness"``
            (OpenSeqSLAM's ratio, default) or ``"score"`` (the raw trajectory score).
        top_k: length of ``Match.ranked`` (None: not returned).
    """

    def __init__(
        self,
        *,
        image_size: tuple[int, int] = (32, 64),
        patch_size: int = 8,
        ds: int = 10,
        v_min: float = 0.8,
        v_max: float = 1.2,
        v_step: float = 0.1,
        contrast_window: int = 10,
        uniqueness_window: int = 10,
        window: WindowMode = "centered",
        confidence: ConfidenceMode = "uniqueness",
        top_k: int | None = 5,
    ) -> None:
        self.image_size = _check_image_size(tuple(image_size), patch_size)
        self.patch_size = int(patch_size)
        query_anchor(ds, window)  # validates ds and window
        if confidence not in _CONFIDENCE_MODES:
            raise ValueError(f"confidence must be one of {_CONFIDENCE_MODES}, got {confidence!r}")
        if contrast_window < 2:
            raise ValueError(f"contrast_window must be >= 2 frames, got {contrast_window}")
        if uniqueness_window < 0:
            raise ValueError(f"uniqueness_window must be >= 0, got {uniqueness_window}")
        if top_k is not None and top_k < 1:
            raise ValueError(f"top_k must be >= 1 or None, got {top_k}")
        self.ds = int(ds)
        self.velocities = make_velocities(v_min, v_max, v_step)
        self.contrast_window = int(contrast_window)
        self.uniqueness_window = int(uniqueness_window)
        self.window = window
        self.confidence = confidence
        self.top_k = top_k

    def __repr__(self) -> str:
        return (
            f"SeqSLAM(image_size={self.image_size}, patch_size={self.patch_size}, ds={self.ds}, "
            f"velocities={self.velocities}, contrast_window={self.contrast_window}, "
            f"uniqueness_window={self.uniqueness_window}, window={self.window!r}, "
            f"confidence={self.confidence!r}, top_k={self.top_k})"
        )

    def preprocess(self, route: Route) -> torch.Tensor:
        """(N, h * w) float32 preprocessed frames of a route (CPU), :func:`seqslam_preprocess`."""
        return preprocess_route(route, self.image_size, self.patch_size)

    def search(self, query_feats: torch.Tensor, ref_feats: torch.Tensor) -> TrajectorySearch:
        """Difference matrix, contrast enhancement and trajectory search.

        Args:
            query_feats: (Q, D) query vectors. ref_feats: (R, D) reference vectors.

        Returns:
            :class:`TrajectorySearch` on the device of ``query_feats``.
        """
        diff = sad_difference_matrix(query_feats, ref_feats)
        enhanced = enhance_contrast(diff, self.contrast_window)
        return trajectory_search(
            enhanced,
            self.ds,
            self.velocities,
            self.window,
            uniqueness_window=self.uniqueness_window,
            top_k=self.top_k,
        )

    def match_features(self, query_feats: torch.Tensor, ref_feats: torch.Tensor) -> Match:
        """Match preprocessed (or any) frame vectors.

        Args:
            query_feats: (Q, D) query vectors. ref_feats: (R, D) reference vectors.

        Returns:
            :class:`Match` with (Q,) index (-1 = no answer), (Q,) cost (uniqueness
            ratio or trajectory score, lower = more confident; +inf = no answer),
            (Q, top_k) ranked and (Q,) speed, the best trajectory's velocity.
        """
        res = self.search(query_feats, ref_feats)
        cost = res.uniqueness if self.confidence == "uniqueness" else res.score
        speed = torch.where(res.index >= 0, res.velocity.double(), torch.full_like(res.velocity.double(), float("nan")))
        return Match(res.index, cost, res.ranked, speed)

    def match_routes(
        self, reference: Route, query: Route, device: str | torch.device = "cpu"
    ) -> Match:
        """Preprocess both routes (CPU) and match query against reference on ``device``.

        Args:
            reference: the reference traverse (R frames). query: the query traverse (Q frames).
            device: where the difference matrix and the search run.

        Returns:
            :class:`Match` as :meth:`match_features`, on ``device``.
        """
        ref = self.preprocess(reference).to(device)
        qry = self.preprocess(query).to(device)
        return self.match_features(qry, ref)
