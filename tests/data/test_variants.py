"""Speed variants: hand-computed frame indices, carried ground truth, the config loader, errors."""

from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate

from mspr_torch.data import Route, RoutePair
from mspr_torch.data.loaders import load_corridor
from mspr_torch.data.variants import (
    SPEED_PROFILES,
    burst_speeds,
    smooth_speeds,
    speed_profile_frames,
    speed_variant,
    stop_speeds,
    true_speed,
    truncate_pair,
    variant_frames,
    with_query_frames,
)


def _pair(n_query: int = 8, n_ref: int = 9, files: bool = False) -> RoutePair:
    """A small pair whose query carries every optional field; random ground truth."""
    rng = np.random.default_rng(0)
    if files:
        frames = [Path(f"/nowhere/q{i:03d}.png") for i in range(n_query)]
    else:
        frames = rng.integers(0, 255, (n_query, 4, 5, 3), dtype=np.uint8)
    query = Route(
        name="dusk",
        frames=frames,
        positions_m=rng.normal(size=(n_query, 2)),
        timestamps_s=0.5 + 0.1 * np.arange(n_query),
        odometry_m=np.cumsum(rng.uniform(0.5, 1.5, n_query)),
    )
    ref = Route(name="day", frames=rng.integers(0, 255, (n_ref, 4, 5, 3), dtype=np.uint8))
    gt = torch.from_numpy(rng.random((n_query, n_ref)) < 0.3)
    return RoutePair("toy", ref, query, gt, {"frames": 2})


def test_constant_four_thirds_drops_every_fourth_frame():
    frames = variant_frames(12, "constant", speed=4 / 3)
    assert frames.tolist() == [0, 1, 2, 4, 5, 6, 8, 9, 10]
    assert frames.dtype == np.int64


def test_constant_three_quarters_repeats_every_third_frame():
    assert variant_frames(7, "constant", speed=0.75).tolist() == [0, 0, 1, 2, 3, 3, 4, 5, 6, 6]


def test_constant_one_and_a_half_drops_every_third_frame():
    assert variant_frames(10, "constant", speed=1.5).tolist() == [0, 1, 3, 4, 6, 7, 9]


def test_constant_one_is_the_identity():
    assert variant_frames(50, "constant", speed=1.0).tolist() == list(range(50))


def test_stop_repeats_one_frame():
    assert stop_speeds(6, stop_frames=3, at_frame=2).tolist() == [1, 1, 0, 0, 0, 1, 1, 1]
    frames = variant_frames(6, "stop", stop_frames=3, at_frame=2)
    assert frames.tolist() == [0, 1, 2, 2, 2, 2, 3, 4, 5]
    # default: the middle of the route; a stop of 0 frames changes nothing
    assert variant_frames(6, "stop", stop_frames=1).tolist() == [0, 1, 2, 3, 3, 4, 5]
    assert variant_frames(6, "stop", stop_frames=0).tolist() == list(range(6))


def test_burst_skips_frames_at_fixed_output_frames():
    speeds = burst_speeds(20, speed=3.0, burst_frames=2, every_frames=10, first_frame=3)
    assert np.flatnonzero(speeds == 3.0).tolist()[:4] == [3, 4, 13, 14]
    frames = speed_profile_frames(20, speeds)
    assert frames.tolist() == [0, 1, 2, 3, 6, 9, 10, 11, 12, 13, 14, 15, 16, 17]


def test_smooth_stays_between_its_speeds_and_reaches_the_end():
    speeds = smooth_speeds(1000, speed_lo=0.7, speed_hi=1.4, period_frames=200)
    assert speeds[0] == pytest.approx(1.05)
    assert speeds.min() >= 0.7 - 1e-12 and speeds.max() <= 1.4 + 1e-12
    assert speeds[:200].min() == pytest.approx(0.7, abs=1e-3)
    assert speeds[:200].max() == pytest.approx(1.4, abs=1e-3)
    frames = speed_profile_frames(1000, speeds)
    assert frames[0] == 0 and frames[-1] >= 998
    assert (np.diff(frames) >= 0).all()


def test_profile_integrates_and_stops_at_the_end():
    assert speed_profile_frames(10, [0, 0, 1, 2]).tolist() == [0, 0, 0, 1, 3]
    assert speed_profile_frames(2, [0, 0, 1, 2]).tolist() == [0, 0, 0, 1]
    # 3 * (4/3) sums to 3.9999999999999996 in float64: still frame 4
    assert speed_profile_frames(10, [4 / 3] * 3).tolist() == [0, 1, 2, 4]
    assert speed_profile_frames(5, []).tolist() == [0]


def test_true_speed():
    assert true_speed([0, 0, 1, 2, 3, 3]).tolist() == [0, 0.5, 1, 1, 0.5, 0]
    speed = true_speed(variant_frames(3001, "constant", speed=4 / 3))
    assert speed.dtype == np.float64 and speed.mean() == pytest.approx(4 / 3, abs=1e-3)
    with pytest.raises(ValueError, match="at least 2"):
        true_speed([3])


@pytest.mark.parametrize("files", [False, True])
def test_with_query_frames_carries_rows_and_fields(files):
    pair = _pair(files=files)
    idx = np.array([0, 0, 3, 7, 2])
    out = with_query_frames(pair, idx, name="dusk@x")
    assert out.query.name == "dusk@x" and out.name == "toy" and out.tolerance == {"frames": 2}
    assert out.reference is pair.reference
    assert torch.equal(out.ground_truth, pair.ground_truth[idx])
    for k, i in enumerate(idx):
        assert torch.equal(out.ground_truth[k], pair.ground_truth[i])
        if files:
            assert out.query.frames[k] == pair.query.frames[i]
        else:
            assert np.array_equal(out.query.image(k), pair.query.image(i))
    assert np.array_equal(out.query.positions_m, pair.query.positions_m[idx])
    assert np.array_equal(out.query.timestamps_s, pair.query.timestamps_s[idx])
    assert np.array_equal(out.query.odometry_m, pair.query.odometry_m[idx])
    assert out.describe()["n_query"] == 5


def test_drop_distance_removes_positions_and_odometry():
    out = with_query_frames(_pair(), [1, 2, 3], drop_distance=True)
    assert out.query.positions_m is None and out.query.odometry_m is None
    assert out.query.distance_along_m() is None
    assert out.query.timestamps_s is not None
    assert out.query.name == "dusk"


def test_speed_variant_names_and_retimes():
    pair = _pair(n_query=8)
    out = speed_variant(pair, "constant", speed=4 / 3)
    assert out.query.name == "dusk@1.33x"
    assert len(out.query) == 6  # 0 1 2 4 5 6
    assert torch.equal(out.ground_truth, pair.ground_truth[[0, 1, 2, 4, 5, 6]])
    assert np.array_equal(out.query.positions_m, pair.query.positions_m[[0, 1, 2, 4, 5, 6]])
    # same frame rate as recorded: 0.1 s apart from the first timestamp
    assert np.allclose(out.query.timestamps_s, 0.5 + 0.1 * np.arange(6))
    assert speed_variant(pair, "stop", stop_frames=2, at_frame=3).query.name == "dusk@stop2@3"
    assert speed_variant(pair, "smooth").query.name == "dusk@0.70-1.40x"
    assert speed_variant(pair, "burst", speed=2, first_frame=1).query.name == "dusk@burst2x"


def test_truncate_pair():
    pair = _pair(n_query=8, n_ref=9)
    out = truncate_pair(pair, 5)
    assert (len(out.reference), len(out.query)) == (5, 5)
    assert out.reference.name == "day[:5]" and out.query.name == "dusk[:5]"
    assert torch.equal(out.ground_truth, pair.ground_truth[:5, :5])
    assert np.array_equal(out.query.positions_m, pair.query.positions_m[:5])
    assert truncate_pair(pair, 100).query is pair.query


def test_load_speed_variant_from_a_nested_config():
    node = {
        "_target_": "mspr_torch.data.variants.load_speed_variant",
        "base": {"_target_": "mspr_torch.data.synthetic.load_synthetic", "n_frames": 40,
                 "image_size": [16, 16]},
        "kind": "constant",
        "speed": 1.5,
        "max_frames": 30,
        "drop_distance": True,
    }
    out = instantiate(node)
    base = instantiate(node["base"])
    assert len(out.reference) == 30
    frames = variant_frames(min(30, len(base.query)), "constant", speed=1.5)
    assert torch.equal(out.ground_truth, base.ground_truth[frames][:, :30])
    assert out.query.distance_along_m() is None and out.reference.distance_along_m() is not None
    assert out.query.name == f"{base.query.name}[:30]@1.50x"
    with pytest.raises(InstantiationException, match="sped"):  # a typo fails when built
        instantiate({**node, "sped": 2.0})


def test_corridor_variant(corridor_dir):
    pair = load_corridor(data_dir=corridor_dir)
    out = speed_variant(pair, "constant", speed=1.5)
    assert len(out.query) == 74  # 0, 1, 3, 4, ..., 109
    assert out.query.frames[2] == pair.query.frames[3]
    frames = variant_frames(111, "constant", speed=1.5)
    assert torch.equal(out.ground_truth, pair.ground_truth[frames])


def test_bad_frames_name_the_value():
    pair = _pair(n_query=8)
    message = r"frames\[2\] = 8 is out of range .* 8 frames \(valid: 0..7\)"
    with pytest.raises(ValueError, match=message):
        with_query_frames(pair, [0, 1, 8])
    with pytest.raises(ValueError, match=r"frames\[1\] = -1"):
        with_query_frames(pair, [0, -1])
    with pytest.raises(ValueError, match=r"frames\[1\] = 1.5"):
        with_query_frames(pair, [0.0, 1.5])
    with pytest.raises(ValueError, match="non-empty 1-D"):
        with_query_frames(pair, [])
    with pytest.raises(ValueError, match="integer indices, got dtype bool"):
        with_query_frames(pair, [True, False])


def test_bad_profiles():
    with pytest.raises(ValueError, match="valid: " + ", ".join(SPEED_PROFILES)):
        variant_frames(10, "reverse")
    with pytest.raises(ValueError, match=r"speeds\[1\] = -1.0"):
        speed_profile_frames(10, [1.0, -1.0])
    with pytest.raises(ValueError, match="speed must be a finite number > 0, got 0"):
        variant_frames(10, "constant", speed=0)
    with pytest.raises(ValueError, match=r"at_frame must be an integer in \[0, 9\], got 10"):
        variant_frames(10, "stop", stop_frames=3, at_frame=10)
    with pytest.raises(ValueError, match="speed_hi must be >= speed_lo"):
        variant_frames(10, "smooth", speed_lo=1.2, speed_hi=0.8)
    with pytest.raises(ValueError, match="n_frames must be an integer >= 1"):
        variant_frames(0, "constant", speed=1.0)
    with pytest.raises(TypeError):
        variant_frames(10, "constant", sped=1.0)
