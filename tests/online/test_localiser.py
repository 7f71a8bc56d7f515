"""The streaming Localiser gives the batch pipeline's causal answers, frame by frame.

Batch: :func:`build_inputs` with causal centring and frames as they are (no speed
search, no distance resampling: streaming matches at equal speed) and the default
:class:`MultiScale`. Streaming: one :meth:`Localiser.step` per query image. Answers
must be equal on every frame and confidences equal to float32 rounding (the streaming
rows come from a one-row matrix product and the window sums from another summation
order). On the demo route the localiser comes from a ``train.py`` checkpoint (learned
heads); on GardensPoint from its parts, with perturbed (non-identity) heads.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from mspr_torch.data.loaders import load_gardens_point
from mspr_torch.features.extract import extract_features
from mspr_torch.features.pixels import PixelsBackbone
from mspr_torch.features.pca import PCA
from mspr_torch.heads import HeadBank
from mspr_torch.matching import SequenceMatcher
from mspr_torch.methods import MultiScale, build_inputs
from mspr_torch.online import Localiser
from mspr_torch.pipeline.checkpoints import checkpoint_file, run_state
from mspr_torch.scales import Scale
from mspr_torch.training import load_head_checkpoint
from mspr_torch.verification import CoarseToFine
import mspr_torch.pipeline as pipeline
from tests.helpers import FAST, compose_config, pixel_demo_parts

WARMUP = 20.0


def batch_causal(pair, reference, query, bank, matcher, verifier_factory):
    inputs = build_inputs(pair, reference, query, bank, matcher, torch.device("cpu"), centring="causal",
                          centring_warmup_frames=WARMUP, resample_step_m=None, speed_search=None)
    return MultiScale(verifier=verifier_factory).run("multi_scale", inputs).results[0].match


def stream(loc: Localiser, route):
    return [loc.step(route.image(i)) for i in range(len(route))]


def assert_same(results, match):
    index = torch.tensor([-1 if r.index is None else r.index for r in results])
    cost = torch.tensor([r.confidence for r in results], dtype=torch.float64)
    assert torch.equal(index, match.index), f"answers differ at frames {torch.nonzero(index != match.index).flatten()[:10].tolist()}"
    finite = torch.isfinite(match.cost)
    assert torch.equal(torch.isfinite(cost), finite)
    assert finite.sum() > len(results) // 2
    torch.testing.assert_close(cost[finite], match.cost[finite].double(), rtol=1e-4, atol=1e-4)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_run")
    pipeline.train(compose_config("train", [*FAST, "dataset.n_frames=160", "~methods.seqslam",
                                            "speed_search.when=never", "pipeline.resample_step_m=null"], out))
    return out


def test_streaming_equals_batch_on_the_demo_route(demo_run):
    loc = Localiser.from_checkpoint(demo_run, device="cpu")
    ckpt = load_head_checkpoint(checkpoint_file(demo_run))
    cfg = OmegaConf.create(run_state(ckpt.extra_state, demo_run, "config"))
    pair = instantiate(cfg.dataset)
    results = stream(loc, pair.query)
    query = loc.pca(extract_features(pair.query, loc.backbone, progress=False).float())
    reference = ckpt.extra_state["stream"]["reference_features"]
    match = batch_causal(pair, reference, query, ckpt.bank, instantiate(cfg.matching),
                         instantiate(cfg.verification))
    assert_same(results, match)
    # the result carries what a robot needs
    r = results[-1]
    assert r.frame == len(pair.query) - 1 and r.speed == 1.0
    assert r.scales == tuple(s.size for s in ckpt.bank.scales)  # late frames: every scale verified
    assert set(r.agreeing_scales) <= set(r.scales)
    assert results[0].index is None and results[0].scales == ()  # no window fits yet


def test_streaming_equals_batch_on_gardens_point(gardens_point_dir):
    pair = load_gardens_point(data_dir=gardens_point_dir, reference="day_left", query="night_right")
    backbone = PixelsBackbone(image_size=(24, 32))
    ref_raw = extract_features(pair.reference, backbone, progress=False)
    pca = PCA(n_components=16).fit(ref_raw.double()).float()
    reference = pca(ref_raw)
    query = pca(extract_features(pair.query, backbone, progress=False))
    bank = HeadBank([Scale(size=s, offsets=2) for s in (5, 10, 20)], in_dim=16)
    with torch.no_grad():  # heads that are not the identity
        bank.L.add_(0.2 * torch.randn(bank.L.shape, generator=torch.Generator().manual_seed(0)))
    matcher = SequenceMatcher()
    loc = Localiser(backbone=backbone, pca=pca, bank=bank, reference=reference,
                    verifier=CoarseToFine(matcher=matcher), warmup_frames=WARMUP)
    results = stream(loc, pair.query)
    assert_same(results, batch_causal(pair, reference, query, bank, matcher, CoarseToFine))
    # reset starts a new traverse: the same answers again
    loc.reset()
    again = stream(loc, pair.query)
    assert [r.index for r in again] == [r.index for r in results]


def test_threshold_withholds_unconfident_answers():
    bank = HeadBank([Scale(size=s, offsets=1) for s in (3, 6)], in_dim=4)
    g = torch.Generator().manual_seed(0)
    reference = torch.randn(50, 4, generator=g).cumsum(0)
    loc = Localiser(backbone=PixelsBackbone(image_size=(2, 2)), pca=PCA(n_components=4).fit(torch.randn(20, 12, generator=g)),
                    bank=bank, reference=reference, verifier=CoarseToFine(matcher=SequenceMatcher()))
    results = [loc.step_features(reference[i] + 0.1 * torch.randn(4, generator=g)) for i in range(30)]
    answered = [r for r in results if r.candidate >= 0]
    cut = float(np.median([r.confidence for r in answered]))
    loc.threshold = cut
    loc.reset()
    again = [loc.step_features(reference[i] + 0.1 * torch.randn(4, generator=torch.Generator().manual_seed(i)))
             for i in range(30)]
    for r in again:
        assert (r.index is not None) == (r.candidate >= 0 and r.confidence <= cut)
        assert r.accepted == (r.index is not None)


def test_bad_input_is_named(demo_run, tmp_path):
    loc = Localiser.from_checkpoint(demo_run, device="cpu")
    h, w = loc.frame_shape[:2]
    with pytest.raises(ValueError, match=rf"image is {h + 1}x{w} but the checkpoint's reference frames are {h}x{w}"):
        loc.step(np.zeros((h + 1, w, 3), np.uint8))
    with pytest.raises(ValueError, match=r"shape \(.*4\).*RGB"):
        loc.step(np.zeros((h, w, 4), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        loc.step(np.zeros((h, w, 3), np.float32))
    loose = Localiser.from_checkpoint(demo_run, device="cpu", strict_frame_shape=False)
    assert loose.step(np.zeros((h + 1, w, 3), np.uint8)).frame == 0  # resized by the backbone
    # a checkpoint without the streaming block (an older run) is refused, naming the file
    ckpt = torch.load(checkpoint_file(demo_run), weights_only=False)
    del ckpt["mspr_heads"]["extra_state"]["stream"]
    old = tmp_path / "old.ckpt"
    torch.save(ckpt, old)
    with pytest.raises(ValueError, match=r"old\.ckpt.*without the reference's features"):
        Localiser.from_checkpoint(old, device="cpu")


def test_centre_anchored_windows_are_refused():
    bank = HeadBank([Scale(size=3, offsets=1)], in_dim=2)
    with pytest.raises(ValueError, match="anchor=end"):
        Localiser(backbone=PixelsBackbone(image_size=(2, 2)), pca=PCA(n_components=2), bank=bank,
                  reference=torch.zeros(10, 2), verifier=CoarseToFine(matcher=SequenceMatcher(anchor="center")))


def test_localise_command_streams_a_folder_and_a_video(demo_run, tmp_path):
    import csv

    import cv2

    from mspr_torch.online.run import COLUMNS, localise

    ckpt = load_head_checkpoint(checkpoint_file(demo_run))
    pair = instantiate(OmegaConf.create(run_state(ckpt.extra_state, demo_run, "config")).dataset)
    folder = tmp_path / "frames"
    folder.mkdir()
    n = 40
    for i in range(n):  # PNG is lossless: the folder's answers are the in-memory stream's
        cv2.imwrite(str(folder / f"f{i}.png"), cv2.cvtColor(pair.query.image(i), cv2.COLOR_RGB2BGR))
    out = tmp_path / "answers.csv"
    cfg = compose_config("localise", [f"checkpoint={demo_run}", f"source={folder}", f"out={out}", "device=cpu",
                                      f"live_plot={tmp_path / 'live.png'}", "live_plot_every=10", "progress=false"])
    assert localise(cfg) == out
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == list(COLUMNS) and len(rows) == n
    # natural order: f2 before f10
    assert [r["name"] for r in rows[:3]] == ["f0.png", "f1.png", "f2.png"]
    loc = Localiser.from_checkpoint(demo_run, device="cpu")
    want = [loc.step(pair.query.image(i)) for i in range(n)]
    assert [r["reference_index"] for r in rows] == ["" if w.index is None else str(w.index) for w in want]
    assert (tmp_path / "live.png").stat().st_size > 0
    assert not (tmp_path / "answers.csv.partial").exists()
    # a video file: one row per decoded frame
    video = tmp_path / "drive.avi"
    h, w = pair.query.image(0).shape[:2]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    for i in range(n):
        writer.write(cv2.cvtColor(pair.query.image(i), cv2.COLOR_RGB2BGR))
    writer.release()
    out2 = tmp_path / "video.csv"
    localise(compose_config("localise", [f"checkpoint={demo_run}", f"source={video}", f"out={out2}",
                                         "device=cpu", "progress=false", "print_every=0"]))
    assert len(list(csv.DictReader(out2.open()))) == n
    with pytest.raises(FileNotFoundError, match="no such image folder or video file"):
        localise(compose_config("localise", [f"checkpoint={demo_run}", f"source={tmp_path / 'nope'}",
                                             f"out={out2}", "device=cpu"]))


def test_one_window_diagonal_sums_equal_sequence_cost():
    from mspr_torch.matching import sequence_cost
    from mspr_torch.matching.single_scale import diagonal_sums

    g = torch.Generator().manual_seed(0)
    ring = torch.rand(3, 40, 50, generator=g, dtype=torch.float64)
    rows = ring[:, 7:19]  # a slice of a larger buffer, read in place
    want = sequence_cost(rows, 12)[:, 0]  # (M, P): the one window
    torch.testing.assert_close(diagonal_sums(rows), want)
    loop = torch.tensor([[sum(float(rows[m, t, p + t]) for t in range(12)) for p in range(50 - 11)] for m in range(3)],
                        dtype=torch.float64)
    torch.testing.assert_close(diagonal_sums(rows), loop)


def test_streaming_on_distance_steps_equals_batch_with_odometry():
    # the demo route's query drives at 0.7-1.3x with a drifting odometer: batch matching
    # resamples both traverses by distance; streaming gets the odometry frame by frame
    pair, backbone, pca, reference, query, bank = pixel_demo_parts(220)
    matcher = SequenceMatcher()
    inputs = build_inputs(pair, reference, query, bank, matcher, torch.device("cpu"), centring="causal",
                          centring_warmup_frames=WARMUP, resample_step_m="auto", speed_search=None)
    assert inputs.resampled is not None
    match = MultiScale(verifier=CoarseToFine).run("multi_scale", inputs).results[0].match
    loc = Localiser(backbone=backbone, pca=pca, bank=bank, reference=reference,
                    verifier=CoarseToFine(matcher=matcher), warmup_frames=WARMUP,
                    reference_distance_m=pair.reference.distance_along_m(), step_m="auto")
    assert loc.distance_steps and loc.step_m == pytest.approx(float(np.median(np.diff(pair.reference.distance_along_m()))))
    odo = pair.query.distance_along_m()
    results = [loc.step(pair.query.image(i), odometry=float(odo[i])) for i in range(len(pair.query))]
    assert_same(results, match)
    with pytest.raises(ValueError, match="pass odometry="):
        loc.step(pair.query.image(0))
    with pytest.raises(ValueError, match="must not decrease"):
        loc.step(pair.query.image(0), odometry=float(odo[-1]) - 5.0)
