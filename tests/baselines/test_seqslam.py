"""SeqSLAM: batched steps against plain loops, options, config, and GardensPoint accuracy."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mspr_torch.baselines import (
    SeqSLAM,
    enhance_contrast,
    make_velocities,
    sad_difference_matrix,
    seqslam_preprocess,
    trajectory_search,
)
from mspr_torch.baselines.seqslam import trajectory_offsets
from mspr_torch.data import Route, frame_tolerance_mask, list_images
from mspr_torch.match import Match
from mspr_torch.matching import sliding_zscore

sys.path.insert(0, str(Path(__file__).parent))
from seqslam_loops import (  # noqa: E402
    enhance_loop,
    patch_normalise_loop,
    sad_loop,
    search_loop,
)

CONF = Path(__file__).resolve().parents[2] / "conf" / "baselines" / "seqslam.yaml"


# ----------------------------------------------------------------------------- helpers


def recall_at_1(match: Match, gt: torch.Tensor) -> float:
    """Correct answered query frames / query frames with ground truth."""
    ok = match.answered
    correct = torch.zeros_like(ok)
    correct[ok] = gt[ok.nonzero().squeeze(1), match.index[ok]]
    return float(correct.sum()) / int(gt.any(dim=1).sum())


def recall_at_100p(match: Match, gt: torch.Tensor) -> float:
    """Largest recall over cost thresholds (accept cost <= threshold) with precision exactly 1."""
    ok = match.answered
    idx = ok.nonzero().squeeze(1)
    cost = match.cost[idx]
    correct = gt[idx, match.index[idx]]
    best = 0
    for thr in torch.unique(cost):
        accepted = cost <= thr
        if bool(correct[accepted].all()):
            best = max(best, int(accepted.sum()))
    return best / int(gt.any(dim=1).sum())


# ----------------------------------------------------------------------------- pure steps


def test_sad_difference_matrix_matches_loop():
    g = torch.Generator().manual_seed(0)
    q = torch.randint(0, 256, (7, 12), generator=g).double()
    r = torch.randint(0, 256, (9, 12), generator=g).double()
    out = sad_difference_matrix(q, r)
    assert out.shape == (7, 9) and out.dtype == torch.float64
    np.testing.assert_allclose(out.numpy(), sad_loop(q.numpy(), r.numpy()), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "n_q, n_r, d, lo, hi, code_bytes",
    [
        (7, 9, 12, 119, 135, None),  # tiny blocks: padded to _int_mm's 17 rows
        (40, 33, 13, 0, 5, None),  # D * steps = 65: code padded to a multiple of 8
        (50, 61, 24, -3, 3, 24 * 6 * 8),  # negative values; 8-row blocks, many of them
        (30, 20, 5, 4, 4, None),  # one level: every difference 0
    ],
)
def test_integer_sad_matches_cdist(monkeypatch, n_q, n_r, d, lo, hi, code_bytes):
    import mspr_torch.baselines.seqslam as seqslam

    if code_bytes is not None:
        monkeypatch.setattr(seqslam, "_SAD_CODE_BYTES", code_bytes)
    g = torch.Generator().manual_seed(n_q)
    q = torch.randint(lo, hi + 1, (n_q, d), generator=g).float()
    r = torch.randint(lo, hi + 1, (n_r, d), generator=g).float()
    assert seqslam._integer_levels(q, r) is not None  # the fast path is the one tested
    out = sad_difference_matrix(q, r)
    np.testing.assert_array_equal(out.numpy(), (torch.cdist(q, r, p=1.0) / d).numpy())


def test_sad_falls_back_off_the_integer_path():
    import mspr_torch.baselines.seqslam as seqslam

    g = torch.Generator().manual_seed(3)
    q = torch.randint(0, 10, (6, 8), generator=g).double()
    r = torch.randint(0, 10, (5, 8), generator=g).double()
    r[0, 0] = 0.5  # one non-integer value: cdist
    assert seqslam._integer_levels(q, r) is None
    wide = q.clone()
    wide[0, 0] = 200.0  # range beyond the code's budget: cdist
    assert seqslam._integer_levels(wide, q) is None
    for a, b in ((q, r), (wide, q)):
        np.testing.assert_allclose(
            sad_difference_matrix(a, b).numpy(), sad_loop(a.numpy(), b.numpy()), atol=1e-12
        )


def test_sad_on_preprocessed_images_is_exact():
    """Real preprocessing output (17 levels) through the integer path equals cdist."""
    g = torch.Generator().manual_seed(5)
    imgs = (torch.rand(24, 32, 64, generator=g) * 255).to(torch.uint8).numpy()
    imgs[3] = 77  # a constant frame: every patch 127
    feats = seqslam_preprocess(imgs)
    out = sad_difference_matrix(feats[:11], feats[11:])
    expected = torch.cdist(feats[:11], feats[11:], p=1.0) / feats.shape[1]
    np.testing.assert_array_equal(out.numpy(), expected.numpy())


@pytest.mark.parametrize("window", [10, 4, 7])
def test_enhance_contrast_matches_loop(window):
    g = torch.Generator().manual_seed(1)
    diff = torch.rand(6, 23, generator=g, dtype=torch.float64) * 50
    diff[2, 5:18] = 3.0  # constant windows: std 0 -> 0
    out = enhance_contrast(diff, window)
    np.testing.assert_allclose(out.numpy(), enhance_loop(diff.numpy(), window), rtol=0, atol=1e-9)
    assert float(out.min()) == 0.0


@pytest.mark.parametrize("window", [10, 5])
def test_enhance_contrast_vs_matchers_sliding_zscore(window):
    """Same window as matching's sliding_zscore; sample std instead of population, then shifted."""
    g = torch.Generator().manual_seed(3)
    diff = torch.rand(4, 30, generator=g, dtype=torch.float64) * 20 + 1
    half = window // 2
    cols = torch.arange(30)
    count = ((cols + half).clamp(max=29) - (cols - half).clamp(min=0) + 1).double()  # (R,)
    z = sliding_zscore(diff, window) * torch.sqrt((count - 1) / count)  # population -> sample
    torch.testing.assert_close(enhance_contrast(diff, window), z - z.min(), rtol=0, atol=1e-9)


def test_enhance_contrast_float32_close_to_float64():
    diff = torch.rand(5, 300, generator=torch.Generator().manual_seed(2)) * 1000 + 5000
    out32 = enhance_contrast(diff, 10)
    out64 = enhance_contrast(diff.double(), 10)
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), out64, rtol=0, atol=1e-4)


@pytest.mark.parametrize(
    "ds, moves, den, window",
    [
        (6, [8, 9, 10, 11, 12], 10, "centered"),  # OpenSeqSLAM's velocity grid
        (6, [8, 9, 10, 11, 12], 10, "end"),
        (5, [8, 10, 12], 10, "end"),  # odd ds is fine at the window end
        (4, [5, 10, 15], 10, "centered"),  # slow velocities: reported frame clamped
    ],
)
def test_trajectory_search_matches_loop(ds, moves, den, window):
    g = torch.Generator().manual_seed(ds * 7 + len(moves))
    dd = torch.rand(31, 37, generator=g, dtype=torch.float64)
    velocities = [m / den for m in moves]
    res = trajectory_search(dd, ds, velocities, window, uniqueness_window=6, top_k=4)
    index, score, uniq, ranked = search_loop(dd.numpy(), ds, moves, den, window, 6, 4)
    assert torch.equal(res.index, torch.from_numpy(index))
    assert torch.equal(res.score, torch.from_numpy(score))  # identical, float64
    assert torch.equal(res.uniqueness, torch.from_numpy(uniq))
    assert torch.equal(res.ranked, torch.from_numpy(ranked))
    anchor = ds // 2 if window == "centered" else ds
    assert (res.index[:anchor] == -1).all() and (res.index[31 - (ds - anchor) :] == -1).all()
    assert (res.index[anchor : 31 - (ds - anchor)] >= 0).all()


def test_trajectory_search_more_queries_than_references():
    dd = torch.rand(40, 15, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    res = trajectory_search(dd, 10, make_velocities(), "centered", uniqueness_window=10, top_k=3)
    index, score, uniq, ranked = search_loop(dd.numpy(), 10, [8, 9, 10, 11, 12], 10, "centered", 10, 3)
    assert torch.equal(res.index, torch.from_numpy(index))
    assert torch.equal(res.uniqueness, torch.from_numpy(uniq))
    assert torch.equal(res.ranked, torch.from_numpy(ranked))


def test_trajectory_search_no_full_window():
    res = trajectory_search(torch.rand(8, 20), 10, [1.0], "centered")
    assert (res.index == -1).all() and torch.isinf(res.score).all()


def test_velocities_and_offsets():
    assert make_velocities(0.8, 1.2, 0.1) == [0.8, 0.9, 1.0, 1.1, 1.2]
    offs = trajectory_offsets(10, make_velocities())
    moves = torch.tensor([8, 9, 10, 11, 12])[:, None]
    assert torch.equal(offs, torch.arange(11)[None, :] * moves // 10)  # OpenSeqSLAM's floor
    with pytest.raises(ValueError, match="v_min"):
        make_velocities(1.2, 0.8, 0.1)


def test_patch_normalisation_matches_loop():
    rng = np.random.default_rng(4)
    gray = rng.integers(0, 256, (3, 16, 24), dtype=np.uint8)
    gray[1, :8, :8] = 200  # constant patch -> 127
    gray[2, 8:, 8:16] = rng.integers(0, 2, (8, 8)) * 255  # two levels: |z| near 1
    out = seqslam_preprocess(gray, image_size=(16, 24), patch_size=8)
    assert out.shape == (3, 16 * 24) and out.dtype == torch.float32
    for i in range(3):
        np.testing.assert_array_equal(out[i].numpy(), patch_normalise_loop(gray[i], 8))
    assert (out[1].view(16, 24)[:8, :8] == 127).all()


def test_preprocess_rgb_downsamples():
    rgb = np.random.default_rng(5).integers(0, 256, (2, 96, 128, 3), dtype=np.uint8)
    out = seqslam_preprocess(rgb)
    assert out.shape == (2, 32 * 64)
    assert out.min() >= 0 and out.max() <= 255 and torch.equal(out, out.round())
    with pytest.raises(ValueError, match="patch_size"):
        seqslam_preprocess(rgb, image_size=(30, 64), patch_size=8)
    with pytest.raises(ValueError, match="uint8"):
        seqslam_preprocess(rgb.astype(np.float32))


# ----------------------------------------------------------------------------- SeqSLAM class


def _synthetic_features(n_ref: int = 80, n_query: int = 60, seed: int = 6):
    """Reference frames with distinct random vectors; query = reference frames 10.. at speed 1."""
    g = torch.Generator().manual_seed(seed)
    ref = torch.rand(n_ref, 32, generator=g, dtype=torch.float64) * 255
    query = ref[10 : 10 + n_query] + torch.randn(n_query, 32, generator=g, dtype=torch.float64) * 5
    return query, ref


@pytest.mark.parametrize("window", ["centered", "end"])
@pytest.mark.parametrize("confidence", ["uniqueness", "score"])
def test_match_features_recovers_synthetic_route(window, confidence):
    query, ref = _synthetic_features()
    seq = SeqSLAM(window=window, confidence=confidence, top_k=3)
    m = seq.match_features(query, ref)
    anchor = 5 if window == "centered" else 10
    valid = torch.arange(60)
    valid = (valid >= anchor) & (valid <= 59 - (10 - anchor))
    assert torch.equal(m.answered, valid)
    assert torch.isinf(m.cost[~valid]).all() and torch.isfinite(m.cost[valid]).all()
    assert torch.equal(m.index[valid], torch.arange(60)[valid] + 10)
    assert m.ranked.shape == (60, 3) and torch.equal(m.ranked[:, 0], m.index)
    res = seq.search(query, ref)
    assert (res.velocity[valid] == 1.0).all() and res.velocity[~valid].isnan().all()
    expected = res.uniqueness if confidence == "uniqueness" else res.score
    assert torch.equal(m.cost, expected)
    if confidence == "uniqueness":
        assert (m.cost[valid] < 0.7).all()  # a clean route is distinctive everywhere


def test_match_routes_from_arrays():
    rng = np.random.default_rng(7)
    frames = rng.integers(0, 256, (40, 32, 64, 3), dtype=np.uint8)
    ref = Route("ref", frames=frames)
    qry = Route("query", frames=frames[5:35].copy())
    m = SeqSLAM(top_k=None).match_routes(ref, qry)
    assert m.ranked is None
    assert torch.equal(m.index[5:25], torch.arange(5, 25) + 5)


def test_invalid_arguments_name_the_value():
    with pytest.raises(ValueError, match="even"):
        SeqSLAM(ds=9)
    with pytest.raises(ValueError, match="'middle'"):
        SeqSLAM(window="middle")
    with pytest.raises(ValueError, match="'ratio'"):
        SeqSLAM(confidence="ratio")
    with pytest.raises(ValueError, match="same D"):
        sad_difference_matrix(torch.zeros(3, 4), torch.zeros(3, 5))
    SeqSLAM(ds=9, window="end")  # odd ds is fine with the window at the end


def test_config_builds_the_defaults():
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    seq = instantiate(OmegaConf.load(CONF))
    assert isinstance(seq, SeqSLAM)
    assert repr(seq) == repr(SeqSLAM())


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gpu_matches_cpu():
    query, ref = _synthetic_features()
    query, ref = query + torch.rand_like(query) * 40, ref
    seq = SeqSLAM()
    cpu = seq.match_features(query, ref)
    gpu = seq.match_features(query.cuda(), ref.cuda())
    assert gpu.index.is_cuda
    assert torch.equal(gpu.index.cpu(), cpu.index)
    torch.testing.assert_close(gpu.cost.cpu(), cpu.cost)


# ----------------------------------------------------------------------------- real data


@pytest.fixture(scope="module")
def gardens_point_features(gardens_point_dir):
    seq = SeqSLAM()
    return {
        name: seq.preprocess(Route(name, frames=list_images(gardens_point_dir / name)))
        for name in ("day_left", "day_right", "night_right")
    }


@pytest.mark.slow
@pytest.mark.parametrize(
    "ref_name, query_name, r1_floor, r100p_floor",
    [
        # Measured with OpenSeqSLAM's defaults (ds=10, contrast window 10, centred,
        # uniqueness confidence), tolerance +-2 frames, 200 query frames:
        #   day_left -> day_right:   R@1 = 0.395, R@100P = 0.010
        #   day_right -> night_right: R@1 = 0.280, R@100P = 0.055
        # (single-frame nearest neighbour on the same vectors: 0.365 / 0.055 and
        # 0.200 / 0.005). Longer sequences help on these short routes (ds=20: R@1 0.57,
        # ds=30: 0.655 day_left -> day_right), and the +-5-frame contrast window is
        # narrow for GardensPoint's slowly changing walking frames: without
        # enhancement R@1 is 0.765 (day_left -> day_right). The floors sit a bit below.
        ("day_left", "day_right", 0.35, 0.005),
        ("day_right", "night_right", 0.24, 0.03),
    ],
)
def test_gardens_point_accuracy(gardens_point_features, ref_name, query_name, r1_floor, r100p_floor):
    feats = gardens_point_features
    m = SeqSLAM().match_features(feats[query_name], feats[ref_name])
    gt = frame_tolerance_mask(200, 200, 2)
    assert int(m.answered.sum()) == 200 - 10  # ds/2 frames at each end have no full window
    r1, r100p = recall_at_1(m, gt), recall_at_100p(m, gt)
    assert r1 >= r1_floor, f"R@1 {r1:.3f} < {r1_floor}"
    assert r100p >= r100p_floor, f"R@100P {r100p:.3f} < {r100p_floor}"
    assert math.isfinite(r1)


def test_match_reports_the_trajectory_velocity():
    """A query that advances 1.2 reference frames per frame is matched at velocity 1.2."""
    g = torch.Generator().manual_seed(0)
    ref = torch.rand(120, 16, generator=g)
    rows = torch.round(torch.arange(0, 119, 1.2)).long()
    query = ref[rows] + 0.01 * torch.rand(len(rows), 16, generator=g)
    match = SeqSLAM(ds=10, v_min=0.8, v_max=1.2, v_step=0.1, contrast_window=10).match_features(query, ref)
    answered = match.index >= 0
    assert answered.sum() > len(rows) // 2
    assert torch.isnan(match.speed[~answered]).all()
    assert float(match.speed[answered].median()) == pytest.approx(1.2)
