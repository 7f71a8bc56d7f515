"""The robot's entry point: one camera frame in, one answer out, as the query is driven.

A :class:`Localiser` holds a trained run (backbone, PCA, heads, the reference's
features) and, as state, only what the next answer needs: the running mean of the
query frames seen so far (causal centring, :mod:`mspr_torch.matching.centring`) and,
per scale, the distance rows of the last S_max frames to every reference frame under
each head. Each step computes the new frame's rows (one matrix product per head, as
batch matching does) and verifies the window that ends at the new frame with the
batch verifier itself (:class:`~mspr_torch.verification.CoarseToFine` on
:class:`~mspr_torch.matching.ScaleDistances`, ``last_window_only``): every window is
verified on its own, so the answer is the batch pipeline's causal answer for that
frame (tested frame by frame).

    loc = Localiser.from_checkpoint("outputs/train/<run>")
    for image in camera:
        result = loc.step(image)       # result.index: reference frame or None

Frames are matched as they come, under the speed hypotheses of batch matching without
distance (:mod:`mspr_torch.online.speed`: the grid, held stops, the speed profile), or at
equal speed, or, given the odometry of every frame (``step(image, odometry=metres)``), on
the run's distance steps as batch matching does (causal resampling: a step shows the
frame at which it is reached).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mspr_torch.features.base import Backbone, to_tensor
from mspr_torch.features.pca import PCA
from mspr_torch.heads import HeadBank
from mspr_torch.matching import (
    RunningCentring,
    ScaleDistances,
    ScaleEmbeddings,
    SequenceMatcher,
    SpeedSearch,
    centring_mode,
    resample_by_distance,
)
from mspr_torch.matching.sequence import accumulation_dtype
from mspr_torch.online.speed import StreamingSpeedSearch
from mspr_torch.verification import CoarseToFine
from mspr_torch.verification.coarse_to_fine import MultiScaleMatch
from mspr_torch.verification.rules import overlaps

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StepResult:
    """The answer for one query frame.

    Attributes:
        frame: t, the query frame's number (0 for the first frame given).
        index: the matched reference frame, or None (too few frames for the smallest
            window, or not confident enough for ``threshold``).
        confidence: the batch evaluation's score of this answer, a cost (lower = more
            confident; +inf without an answer): the value the PR curves sweep.
        accepted: whether ``confidence`` passes the localiser's threshold (True when it
            has none and there is an answer).
        candidate: the best reference frame whatever the threshold (-1: none).
        scales: window lengths that verified this answer, smallest first.
        agreeing_scales: those whose own best window overlaps the answer's fine window.
        speed: the speed the answer was matched at (reference frames per query frame;
            0 where a stop is held; 1.0 without speed search), None without an answer.
    """

    frame: int
    index: int | None
    confidence: float
    accepted: bool
    candidate: int
    scales: tuple[int, ...]
    agreeing_scales: tuple[int, ...]
    speed: float | None


class Localiser:
    """Online multi-scale localisation against a fixed reference traverse.

    Args:
        backbone: the run's feature extractor. pca: its fitted PCA.
        bank: the trained heads (window lengths in frames).
        reference: (R, P) PCA features of the reference traverse.
        verifier: the run's CoarseToFine (matcher with ``anchor="end"``).
        centring: "causal" or "none" (streaming cannot use the offline mean).
        warmup_frames: the causal running mean's prior weight in frames.
        device: where features and matching run.
        threshold: answers with a confidence (cost) above it are not accepted
            (``index`` None); None: every answer is.
        frame_shape: (H, W, C) of the reference's images, to refuse other cameras;
            None: any image the backbone can resize.
        reference_distance_m: (R,) the reference's distance travelled, for matching on
            distance steps (with ``step_m``); None: frames as they are.
        step_m: the distance step (the run's ``pipeline.resample_step_m``, "auto": the
            reference's median step); every :meth:`step` then needs ``odometry=``.
        speed_search: the speed hypotheses tried on frames matched as they come (the
            run's ``speed_search``; :mod:`mspr_torch.online.speed`); None, or
            ``when="never"``: equal speed. Not with distance steps.
        stop_frames: frames a held stop may add inside the longest window under speed
            search (the rows of that many more frames are kept).
    """

    def __init__(
        self,
        *,
        backbone: Backbone,
        pca: PCA,
        bank: HeadBank,
        reference: torch.Tensor,
        verifier: CoarseToFine,
        centring: str = "causal",
        warmup_frames: float = 0.0,
        device: str | torch.device = "cpu",
        threshold: float | None = None,
        frame_shape: tuple[int, int, int] | None = None,
        reference_distance_m: np.ndarray | None = None,
        step_m: float | str | None = None,
        speed_search: SpeedSearch | None = None,
        stop_frames: int = 256,
    ) -> None:
        if verifier.matcher.anchor != "end" or verifier.matcher.stride != 1:
            raise ValueError(
                f"streaming answers each frame as it comes: it needs matching.anchor=end and "
                f"matching.stride=1, got anchor={verifier.matcher.anchor!r}, stride={verifier.matcher.stride}"
            )
        if centring not in ("causal", "none"):
            raise ValueError(f"streaming centring must be 'causal' or 'none' (the offline mean needs "
                             f"future frames), got {centring!r}")
        if reference.ndim != 2 or reference.shape[1] != bank.in_dim:
            raise ValueError(f"reference must be (R, {bank.in_dim}) PCA features, got {tuple(reference.shape)}")
        self.device = torch.device(device)
        self.backbone = backbone.to(self.device).eval()
        self.pca = pca.float().to(self.device)
        self.bank = bank.to(self.device).eval()
        self.verifier = verifier
        self.matcher: SequenceMatcher = verifier.matcher
        self.threshold = None if threshold is None else float(threshold)
        self.frame_shape = None if frame_shape is None else tuple(int(v) for v in frame_shape)
        reference = reference.float().to(self.device)
        raw_reference = reference  # stops are found on the features as extracted
        self.centring = centring
        ref_mean = reference.mean(0)
        self._ref_mean = ref_mean if centring == "causal" else None
        reference = reference - ref_mean if centring == "causal" else reference
        # Distance steps: the reference resampled as batch matching does (nearest frame per
        # step); the query's steps come one by one from the odometry given to step().
        self._ref_steps = None
        if step_m is not None:
            if reference_distance_m is None:
                raise ValueError("step_m needs the reference's distance (reference_distance_m)")
            dist = np.asarray(reference_distance_m, dtype=np.float64)
            if dist.shape != (reference.shape[0],):
                raise ValueError(f"reference_distance_m must be ({reference.shape[0]},), got {dist.shape}")
            if step_m == "auto":
                step_m = float(np.median(np.diff(dist)))
            self.step_m = float(step_m)
            self._ref_steps = resample_by_distance(dist, self.step_m)
            reference = reference[self._ref_steps.frames.to(self.device)]
        else:
            self.step_m = None
        self.sizes = [int(s.size) for s in bank.scales]
        self.n_ref = reference.shape[0]  # reference frames, or distance steps
        self.n_reference_frames = int(reference_distance_m.shape[0]) if self._ref_steps is not None \
            else self.n_ref
        too_long = [s for s in self.sizes if s > self.n_ref]
        if too_long:
            raise ValueError(f"windows {too_long} are longer than the reference ({self.n_ref} frames)")
        with torch.inference_mode():
            self._scales = [ScaleEmbeddings(w, torch.zeros(bank.embed_scale(reference[:1], s.size).shape[0], w,
                                                           bank.out_dim, device=self.device),
                                            bank.embed_scale(reference, s.size))
                            for s, w in zip(bank.scales, self.sizes)]
            # Stored transposed: one query row against (E + 2, R) contiguous columns is a
            # fast plain product (the row-major (R, E + 2) layout suits many rows at once).
            self._ref_terms = [
                self.matcher.reference_terms(s).transpose(1, 2).contiguous().transpose(1, 2)
                if self.matcher._plain_distances() else None
                for s in self._scales
            ]
        self._centre = RunningCentring(torch.zeros_like(ref_mean), warmup_frames) if centring == "causal" else None
        self.history = max(self.sizes)
        self._speed = None
        if speed_search is not None and speed_search.when != "never":
            if step_m is not None:
                raise ValueError("speed search is streamed on frames matched as they come, not on distance "
                                 "steps (distance resampling already matches the query's speed)")
            self.history = max(self.history, StreamingSpeedSearch.history_needed(speed_search, self.sizes,
                                                                                  stop_frames))
            self._speed = StreamingSpeedSearch(speed_search, verifier, self.sizes, raw_reference.cpu(), self.history)
        self.reset()

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_checkpoint(
        cls, run: str | Path, *, device: str | torch.device = "auto", threshold: float | None = None,
        strict_frame_shape: bool = True, distance_steps: bool = False, speed_search: bool | None = None,
    ) -> Localiser:
        """The localiser of a ``train.py`` run (its directory or its ``heads.ckpt``).

        Args:
            run: the run directory or checkpoint file.
            device: "auto" (CUDA when available), "cpu", "cuda:1", ...
            threshold: see :class:`Localiser`.
            strict_frame_shape: refuse images of another size or channel count than
                the reference's (False: any image, resized by the backbone).
            distance_steps: match on distance steps of the run's
                ``pipeline.resample_step_m`` (the reference must have had distance);
                every step then takes ``odometry=``. False: frames as they come.
            speed_search: on frames as they come, try the run's speed hypotheses
                (``speed_search``). None: as the run would, with the reference's length
                standing in for the drive's, which a stream cannot know ("auto": when
                ``min_speed`` x R >= ``min_windows`` x S_max; "never": off); True: on;
                False: equal speed. Never with ``distance_steps``.
        """
        from mspr_torch.pipeline.checkpoints import checkpoint_file, pca_from_state, run_state
        from mspr_torch.pipeline.stages import resolve_device
        from mspr_torch.training import load_head_checkpoint

        path = checkpoint_file(run)
        ckpt = load_head_checkpoint(path, map_location="cpu")
        cfg = OmegaConf.create(run_state(ckpt.extra_state, path, "config"))
        pca = pca_from_state(run_state(ckpt.extra_state, path, "pca"))
        if cfg.scales.unit != "frames":
            raise ValueError(f"{path}: scales in {cfg.scales.unit}; streaming matches windows of frames "
                             f"(train with scales.unit=frames)")
        backbone = instantiate(cfg.features.backbone)
        stream = ckpt.extra_state.get("stream")
        if stream is None:
            raise ValueError(
                f"{path}: checkpoint without the reference's features for streaming (written before "
                f"streaming was supported); retrain it with this version of train.py"
            )
        reference = stream["reference_features"]
        if reference.shape[1] != ckpt.bank.in_dim:
            raise ValueError(f"{path}: reference features are {reference.shape[1]}-d but the heads take "
                             f"{ckpt.bank.in_dim}-d features")
        matcher = instantiate(cfg.matching)
        verifier = instantiate(cfg.verification)(matcher=matcher.equal_speed())
        mode = centring_mode(cfg.pipeline.center_per_traverse)
        if mode == "offline":
            log.warning("%s was evaluated with offline centring; streaming centres causally", path)
            mode = "causal"
        shape = stream.get("frame_shape") if strict_frame_shape else None
        ref_dist, step_m = None, None
        if distance_steps:
            ref_dist = stream.get("reference_distance_m")
            step_m = cfg.pipeline.resample_step_m
            if ref_dist is None or step_m in (None, False, "none", "off"):
                raise ValueError(
                    f"{path}: distance_steps=True needs a run that resampled by distance (its reference "
                    f"had odometry or positions, pipeline.resample_step_m={step_m})"
                )
            ref_dist = ref_dist.numpy()
        search = _speed_search(cfg, speed_search, distance_steps, reference.shape[0], max(int(x.size) for x in ckpt.bank.scales))
        return cls(
            backbone=backbone, pca=pca, bank=ckpt.bank, reference=reference, verifier=verifier,
            centring=mode, warmup_frames=float(cfg.pipeline.get("centring_warmup_frames", 0.0)),
            device=resolve_device(str(device)), threshold=threshold,
            frame_shape=None if shape is None else tuple(shape),
            reference_distance_m=ref_dist, step_m=step_m, speed_search=search,
        )

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the query seen so far (a new traverse starts)."""
        self.frame = 0
        self._steps = 0  # query distance steps pushed (distance mode)
        self._odometry0: float | None = None
        self._last_odometry = -math.inf
        self._last: StepResult | None = None
        if self._centre is not None:
            self._centre.reset()
        if self._speed is not None:
            self._speed.reset()
        acc = accumulation_dtype(torch.float32)
        # Per scale, (M, 2 H, R) distance rows: each frame's row is written at slot t % H
        # and t % H + H, so the last H frames, oldest first, are always one contiguous view.
        self._rows = [torch.zeros(s.n_heads, 2 * self.history, self.n_ref, dtype=acc, device=self.device)
                      for s in self._scales]

    # ------------------------------------------------------------------ steps
    def features(self, image: np.ndarray) -> torch.Tensor:
        """(H, W, 3) uint8 RGB (or (H, W) gray) -> (P,) PCA features of the frame."""
        image = self._check_image(image)
        x = to_tensor(self.backbone.prepare(image)[None]).to(self.device)
        with torch.inference_mode():
            return self.pca(self.backbone(x).float())[0]

    @property
    def distance_steps(self) -> bool:
        """Whether answers are matched on distance steps (each step needs ``odometry=``)."""
        return self._ref_steps is not None

    def step(self, image: np.ndarray, odometry: float | None = None) -> StepResult:
        """Localise the next camera frame.

        Args:
            image: (H, W, 3) uint8 RGB or (H, W) gray.
            odometry: distance travelled so far in metres (distance-step localisers only).
        """
        return self.step_features(self.features(image), odometry=odometry)

    def step_features(self, feature: torch.Tensor, odometry: float | None = None) -> StepResult:
        """Localise the next query frame given its (P,) PCA features (and odometry)."""
        if self.distance_steps != (odometry is not None):
            raise ValueError(
                f"this localiser matches on {'distance steps of %.2f m' % self.step_m if self.distance_steps else 'frames'}"
                f": {'pass odometry=<distance travelled, m> with every frame' if self.distance_steps else 'odometry= is not used'}"
                f" (from_checkpoint(..., distance_steps={not self.distance_steps}) for the other)"
            )
        if feature.shape != (self.bank.in_dim,):
            raise ValueError(f"feature must be ({self.bank.in_dim},) PCA features, got {tuple(feature.shape)}")
        if not bool(torch.isfinite(feature).all()):
            raise ValueError(f"query frame {self.frame}: features hold NaN or inf")
        x = feature.float().to(self.device)
        raw = x
        if self._centre is not None:
            x = self._centre.step(x - self._ref_mean)
        t = self.frame
        self.frame += 1
        new_rows = 1
        if self.distance_steps:
            new_rows = self._new_steps(t, float(odometry))
            if new_rows == 0:  # no step completed: the frame keeps the last step's answer
                return replace(self._last, frame=t)
        with torch.inference_mode():
            rows_of = [self.matcher.frame_distances(scale, self.bank.embed_scale(x[None], scale.size), terms)
                       for scale, terms in zip(self._scales, self._ref_terms)]  # (M, 1, R) each
            for _ in range(new_rows):  # a step shows the frame at which it is reached
                k = self._steps
                self._steps += 1
                slot = k % self.history
                for rows, row in zip(self._rows, rows_of):
                    rows[:, slot : slot + 1] = row
                    rows[:, slot + self.history : slot + self.history + 1] = row
            if self._speed is not None:
                a = self._speed.step(raw, self._rows)
                self._last = self._result(t, a.index, a.cost, a.verified, a.speed)
            else:
                self._last = self._verify(t, self._steps - 1, slot)
            return self._last

    def _new_steps(self, t: int, odometry: float) -> int:
        """Query distance steps completed by frame t at ``odometry`` metres."""
        if not math.isfinite(odometry) or odometry < self._last_odometry:
            raise ValueError(f"query frame {t}: odometry={odometry} must be finite and must not decrease "
                             f"(previous {self._last_odometry}): distance travelled, in metres")
        self._last_odometry = odometry
        if self._odometry0 is None:
            self._odometry0 = odometry
        d = odometry - self._odometry0
        n = self._steps
        while n * self.step_m <= d:  # grid points k * step <= d, as resample_by_distance(causal=True)
            n += 1
        return n - self._steps

    def _verify(self, t: int, k: int, slot: int) -> StepResult:
        n = min(k + 1, self.history)  # query frames (or steps) the state holds
        fits = [(s, rows) for s, rows in zip(self.sizes, self._rows) if s <= n]
        if not fits:
            return StepResult(t, None, float("inf"), False, -1, (), (), None)
        end = slot + self.history + 1  # one past the newest row's upper copy
        scales = [ScaleDistances(s, rows[:, end - n : end]) for s, rows in fits]
        result = self.verifier(scales, hierarchy_sizes=self.sizes, last_window_only=True, scale_frames=False)
        return self._result(t, int(result.match.index[-1]), float(result.match.cost[-1]), result, 1.0)

    def _result(self, t: int, index: int, cost: float, result: MultiScaleMatch | None, speed: float) -> StepResult:
        """The StepResult of the answer ``index`` (-1: none) verified by ``result``."""
        if index < 0 or result is None:
            return StepResult(t, None, cost, False, -1, (), (), None)
        # scales that verified the last window: those whose own hypothesis exists
        used = [p for p in result.per_scale if int(p.ref_start[-1]) >= 0]
        fine = used[0]
        fine_start = self._fine_start(index, fine.size)
        agree = tuple(
            p.size for p in used
            if bool(overlaps(torch.tensor([fine_start]), fine.size, p.ref_start[-1:][None], [p.size],
                             self.verifier.rule.fine_margin if hasattr(self.verifier.rule, "fine_margin") else 0)[0, 0])
        )
        accepted = self.threshold is None or cost <= self.threshold
        if self._ref_steps is not None:  # a reference step -> the reference frame shown at it
            index = int(self._ref_steps.frames[index])
        return StepResult(
            t, index if accepted else None, cost, accepted, index, tuple(p.size for p in used), agree, float(speed),
        )

    @staticmethod
    def _fine_start(index: int, size: int) -> int:
        """Fine window start whose last frame is aligned with reference frame ``index``."""
        return index - (size - 1)

    def _check_image(self, image: np.ndarray) -> np.ndarray:
        """The image as (H, W, 3) uint8 RGB, or a ValueError naming its shape and the expected one."""
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise ValueError(f"image must be a uint8 numpy array (H, W, 3) RGB, got "
                             f"{getattr(image, 'dtype', type(image).__name__)}")
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[..., 0]
        if image.ndim == 2:  # gray: the backbones take RGB
            image = np.repeat(image[..., None], 3, axis=2)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image has shape {image.shape}; the backbone takes (H, W, 3) RGB or (H, W) gray")
        want = self.frame_shape
        if want is not None and image.shape[:2] != want[:2]:
            raise ValueError(
                f"image is {image.shape[0]}x{image.shape[1]} but the checkpoint's reference frames are "
                f"{want[0]}x{want[1]} (another camera or resolution?); resize it, or load with "
                f"strict_frame_shape=False to let the backbone resize any image"
            )
        return image


def _speed_search(cfg, wanted: bool | None, distance_steps: bool, n_reference: int, longest: int) -> SpeedSearch | None:
    """The run's speed search for a stream, or None (equal speed); see :meth:`Localiser.from_checkpoint`."""
    node = OmegaConf.select(cfg, "speed_search")
    if wanted is False or (wanted is None and (node is None or distance_steps)):
        return None
    if distance_steps:
        raise ValueError("speed_search=True needs frames as they come (distance_steps=False): distance "
                         "resampling already matches the query's speed")
    search = instantiate(node) if node is not None else SpeedSearch()
    if wanted is None:
        if search.when == "never":
            return None
        if search.when == "auto" and not search.active(False, n_reference, longest):
            log.info("speed search off: the reference's %d frames are too few for speeds down to %.2f with "
                     "%d-frame windows (speed_search.min_windows=%g)", n_reference, min(search.speeds),
                     longest, search.min_windows)
            return None
    elif search.when == "never":
        search.when = "always"
    return search
