"""Odometry: reading a user's CSV, simulating drift, and saying when distance is the ground truth's."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from mspr_torch.data.ground_truth import metre_tolerance_mask
from mspr_torch.data.odometry import read_odometry_csv, simulate_odometry, write_odometry_csv
from mspr_torch.data.route import Route, RoutePair
from mspr_torch.data.synthetic import load_synthetic
from mspr_torch.pipeline.stages import distance_provenance
from tests.helpers import compose_config


def test_csv_round_trip_and_errors_name_file_and_line(tmp_path):
    path = tmp_path / "odo.csv"
    write_odometry_csv(path, np.array([0.0, 1.5, 2.25]))
    np.testing.assert_allclose(read_odometry_csv(path, 3), [0.0, 1.5, 2.25])
    with pytest.raises(ValueError, match=r"odo\.csv has 3 rows but its traverse has 4 frames"):
        read_odometry_csv(path, 4)
    bad = tmp_path / "bad.csv"
    bad.write_text("distance_m\n0\nfast\n")
    with pytest.raises(ValueError, match=r"bad\.csv line 3: distance_m='fast' is not a number"):
        read_odometry_csv(bad, 2)
    bad.write_text("distance_m\n0\n2\n1\n")
    with pytest.raises(ValueError, match=r"bad\.csv line 4: distance decreases"):
        read_odometry_csv(bad, 3)
    bad.write_text("metres\n0\n")
    with pytest.raises(ValueError, match=r"bad\.csv: expected a header with column 'distance_m'"):
        read_odometry_csv(bad, 1)
    bad.write_text("distance_m\n0\nnan\n")
    with pytest.raises(ValueError, match="not finite"):
        read_odometry_csv(bad, 2)
    with pytest.raises(FileNotFoundError, match="odometry CSV not found"):
        read_odometry_csv(tmp_path / "none.csv", 1)


def test_simulated_odometry_drifts_by_its_scale_error():
    t = np.linspace(0, 2 * np.pi, 2001)
    pos = np.stack([100 * np.cos(t), 100 * np.sin(t)], 1)  # a 628 m loop
    true = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
    odo = simulate_odometry(pos, scale_error=0.04, noise=0.02, seed=1)
    assert odo[0] == 0 and np.all(np.diff(odo) >= 0)
    assert odo[-1] / true[-1] == pytest.approx(1.04, abs=0.005)  # noise averages out, the scale does not
    exact = simulate_odometry(pos, scale_error=0.0, noise=0.0)
    np.testing.assert_allclose(exact, true)


def _pair(odometry: bool) -> RoutePair:
    pos = np.stack([np.arange(20.0), np.zeros(20)], 1)
    frames = np.zeros((20, 1, 1, 3), np.uint8)
    qry = Route("q", frames, positions_m=pos, odometry_m=simulate_odometry(pos) if odometry else None)
    return RoutePair("p", Route("r", frames, positions_m=pos), qry,
                     torch.as_tensor(metre_tolerance_mask(pos, pos, 2.0)), {"metres": 2.0})


def test_resampling_by_ground_truth_positions_is_recorded_and_warned(caplog, tmp_path):
    cfg = compose_config("train", [], tmp_path)
    with caplog.at_level(logging.WARNING):
        both_positions = distance_provenance(cfg, _pair(odometry=False))
    assert both_positions == {"resampled": True, "reference_source": "positions", "query_source": "positions",
                              "same_as_ground_truth": True}
    assert "the ground truth is built from" in caplog.text
    # query odometry alone is not enough: the reference's distance is still its positions
    assert distance_provenance(cfg, _pair(odometry=True))["same_as_ground_truth"] is True
    assert distance_provenance(compose_config("train", ["pipeline.resample_step_m=null"], tmp_path),
                               _pair(odometry=False)) == {"resampled": False}


def test_the_demo_route_resamples_by_drifting_odometry(tmp_path):
    pair = load_synthetic(n_frames=200, image_size=(32, 48))
    cfg = compose_config("train", [], tmp_path)
    info = distance_provenance(cfg, pair)
    assert info == {"resampled": True, "reference_source": "odometry", "query_source": "odometry",
                    "same_as_ground_truth": False}
    # the query's odometer reads about 3 % long against its true path length
    true = np.linalg.norm(np.diff(pair.query.positions_m, axis=0), axis=1).sum()
    assert pair.query.odometry_m[-1] / true == pytest.approx(1.03, abs=0.01)
