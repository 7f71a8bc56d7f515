"""Downsampled grayscale pixels ("Gray"), optionally patch-normalised as in SeqSLAM.

The simplest whole-image descriptor of Chen et al. (2014-2016) and of SeqSLAM
(Milford and Wyeth, ICRA 2012): the frame is converted to grayscale, shrunk to a
thumbnail with area interpolation and flattened. With ``patch_size`` set, each
non-overlapping ``patch_size`` x ``patch_size`` patch is normalised to zero mean
and unit (sample) standard deviation first, as OpenSeqSLAM's ``patchNormalize``
does; see :class:`PixelsBackbone` for where we differ from it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mspr_torch.features.base import Backbone, rgb_to_gray


class PixelsBackbone(Backbone):
    """Grayscale thumbnail, flattened: (B, 3, H, W) in [0, 1] -> (B, H*W).

    Patch normalisation (``patch_size`` not None) follows OpenSeqSLAM's
    ``patchNormalize`` (mode 1): each non-overlapping patch becomes
    ``(p - mean(p)) / std(p)`` with the sample standard deviation (MATLAB ``std``).
    Three deliberate differences, each because the original is an artefact of
    writing into a uint8 image:

    - values stay float; OpenSeqSLAM stores ``127 + round(z)`` in uint8, which
      quantises z to integers;
    - a constant patch (std below ``eps``) becomes 0; OpenSeqSLAM divides 0 by 0
      and the NaN lands in uint8 as 0, i.e. as the darkest value, not as "no contrast";
    - when the thumbnail is not a multiple of ``patch_size``, OpenSeqSLAM leaves the
      border rows/columns that do not fill a whole patch as raw intensities
      (0..255, on another scale than the normalised patches); here the partial
      border patches are normalised over their own pixels. Sizes that divide evenly,
      such as SeqSLAM's 32x64 with 8x8 patches, give identical patches in both.

    Args:
        image_size: (H, W) thumbnail size; frames are shrunk with INTER_AREA by ``prepare``.
        patch_size: side of the normalisation patches in pixels, or None for raw
            intensities in [0, 1].
        eps: standard deviations below this count as a constant patch.
    """

    def __init__(
        self,
        *,
        image_size: tuple[int, int] = (48, 64),
        patch_size: int | None = None,
        eps: float = 1e-6,
    ) -> None:
        super().__init__()
        image_size = tuple(int(v) for v in image_size)
        if len(image_size) != 2 or min(image_size) < 1:
            raise ValueError(f"image_size must be (H, W) with H, W >= 1, got {image_size}")
        if patch_size is not None and int(patch_size) < 2:
            raise ValueError(f"patch_size must be >= 2 pixels or None, got {patch_size}")
        self.input_size = image_size
        self.patch_size = None if patch_size is None else int(patch_size)
        self.eps = float(eps)
        self.out_dim = image_size[0] * image_size[1]

    def config(self) -> dict:
        return {
            "image_size": list(self.input_size),
            "patch_size": self.patch_size,
            "eps": self.eps,
            "interpolation": int(self.interpolation),
        }

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Args: images: (B, 3, H, W) or (B, 1, H, W) float in [0, 1], (H, W) = ``input_size``.

        Returns:
            (B, H*W) features, dtype and device of ``images``.
        """
        if images.ndim != 4 or tuple(images.shape[-2:]) != self.input_size:
            raise ValueError(
                f"images must be (B, C, {self.input_size[0]}, {self.input_size[1]}), "
                f"got {tuple(images.shape)}"
            )
        gray = rgb_to_gray(images)  # [B,1,H,W]
        if self.patch_size is not None:
            gray = patch_normalise(gray, self.patch_size, eps=self.eps)
        return gray.flatten(1)  # [B,1,H,W] -> [B,H*W]


def patch_normalise(
    images: torch.Tensor, patch_size: int, *, eps: float = 1e-6, statistics: str = "sums"
) -> torch.Tensor:
    """Normalise each non-overlapping patch to zero mean, unit sample std.

    Partial patches at the bottom/right border are normalised over their own
    pixels; patches with std < ``eps`` (or a single pixel) become 0.

    Args:
        images: (B, C, H, W) float, e.g. (B, 1, H, W) grayscale.
        patch_size: patch side s in pixels.
        eps: std threshold for a constant patch.
        statistics: how each patch's mean and std are computed. The two agree up to
            rounding; each caller keeps its own so that its results stay the same to
            the last bit (SeqSLAM rounds the z-scores to integers, where one ulp can
            move a value that lies on a half). ``"sums"``: ``mean = sum / count``, then
            ``std = sqrt(sum((p - mean)^2) / (count - 1))`` (:class:`PixelsBackbone`).
            ``"torch"``: :meth:`torch.Tensor.mean` and :meth:`torch.Tensor.std` (Welford)
            over each patch, which needs ``patch_size`` to divide H and W
            (:func:`mspr_torch.baselines.seqslam.seqslam_preprocess`).

    Returns:
        (B, C, H, W) z-scores, same dtype and device.
    """
    if statistics not in ("sums", "torch"):
        raise ValueError(f"statistics must be 'sums' or 'torch', got {statistics!r}")
    b, c, h, w = images.shape
    s = patch_size
    nh, nw = -(-h // s), -(-w // s)  # ceil
    pad_h, pad_w = nh * s - h, nw * s - w
    if statistics == "torch" and (pad_h or pad_w):
        raise ValueError(
            f'statistics="torch" needs patch_size to divide the image size {h} x {w}, '
            f"got {patch_size}"
        )
    x = F.pad(images, (0, pad_w, 0, pad_h))
    # [B,C,nh*s,nw*s] -> [B,C,nh,s,nw,s]
    x = x.view(b, c, nh, s, nw, s)
    if statistics == "sums":
        valid = F.pad(torch.ones_like(images[:1, :1]), (0, pad_w, 0, pad_h))
        valid = valid.view(1, 1, nh, s, nw, s)
        count = valid.sum(dim=(3, 5), keepdim=True)  # [1,1,nh,1,nw,1]
        mean = x.sum(dim=(3, 5), keepdim=True) / count
        centred = (x - mean) * valid
        var = centred.square().sum(dim=(3, 5), keepdim=True) / (count - 1).clamp_min(1)
        std = var.sqrt()
    else:
        # [B,C,nh,s,nw,s] -> [B,C,nh,nw,s,s] -> [B,C,nh,nw,s*s]: one row per patch
        rows = x.permute(0, 1, 2, 4, 3, 5).reshape(b, c, nh, nw, s * s)
        mean = rows.mean(dim=-1, keepdim=True).view(b, c, nh, 1, nw, 1)  # [B,C,nh,1,nw,1]
        std = rows.std(dim=-1, keepdim=True).view(b, c, nh, 1, nw, 1)  # sample std
        centred = x - mean
    z = torch.where(std >= eps, centred / std.clamp_min(eps), torch.zeros_like(centred))
    # [B,C,nh,s,nw,s] -> [B,C,nh*s,nw*s] -> crop the padding
    return z.reshape(b, c, nh * s, nw * s)[:, :, :h, :w]
