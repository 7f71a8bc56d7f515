"""Loaders on the real datasets in ../shared/data, and the bad inputs users hit."""

import shutil

import cv2
import numpy as np
import pytest
import torch

from mspr_torch.data import ImageDecodeError, Route
from mspr_torch.data.loaders import load_corridor, load_folders, load_gardens_point


def test_gardens_point_real(gardens_point_dir):
    pair = load_gardens_point(data_dir=gardens_point_dir, reference="day_right", query="night_right")
    assert (len(pair.reference), len(pair.query)) == (200, 200)
    assert pair.reference.image(0).shape == (540, 960, 3)
    assert pair.query.image(0).shape == (360, 640, 3)
    # ±2 frames, clipped at the ends: 200*5 - 2*(2+1) = 994 correct pairs.
    assert int(pair.ground_truth.sum()) == 994
    assert pair.describe()["tolerance"] == {"frames": 2}


def test_gardens_point_unknown_traverse_lists_valid(gardens_point_dir):
    with pytest.raises(ValueError, match="day_left, day_right, night_right"):
        load_gardens_point(data_dir=gardens_point_dir, reference="dusk")


def test_corridor_real_matches_vpr_bench_file(corridor_dir):
    pair = load_corridor(data_dir=corridor_dir)
    assert (len(pair.reference), len(pair.query)) == (111, 111)
    # The VPR-Bench file is exactly the ±2 frame window, clipped to 0..110.
    q = torch.arange(111)[:, None]
    assert torch.equal(pair.ground_truth, (q - q.T).abs() <= 2)


def test_missing_and_empty_data_dir(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_gardens_point(data_dir=tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="is empty"):
        load_gardens_point(data_dir=tmp_path)
    with pytest.raises(ValueError, match="needs a data_dir"):
        load_corridor(data_dir="???")


def _write_folder(folder, n, seed=0, size=(24, 32)):
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:03d}.png"), rng.integers(0, 255, (*size, 3), dtype=np.uint8))


def test_folders_frame_aligned(tmp_path):
    _write_folder(tmp_path / "a", 8)
    _write_folder(tmp_path / "b", 8, seed=1)
    pair = load_folders(reference_dir=tmp_path / "a", query_dir=tmp_path / "b", tolerance_frames=1)
    assert int(pair.ground_truth.sum()) == 8 * 3 - 2
    assert pair.reference.image(3).shape == (24, 32, 3)


def test_folders_mismatched_counts_named(tmp_path):
    _write_folder(tmp_path / "a", 8)
    _write_folder(tmp_path / "b", 6)
    with pytest.raises(ValueError, match="6 query vs 8 reference"):
        load_folders(reference_dir=tmp_path / "a", query_dir=tmp_path / "b")


def test_folders_pairing_by_name(tmp_path):
    _write_folder(tmp_path / "a", 8)
    _write_folder(tmp_path / "b", 8)
    (tmp_path / "b" / "000.png").unlink()
    pair = load_folders(reference_dir=tmp_path / "a", query_dir=tmp_path / "b", pairing="name")
    assert len(pair.reference) == len(pair.query) == 7
    assert pair.reference.frames[0].name == pair.query.frames[0].name == "001.png"


def test_folders_positions_metres_and_latlon(tmp_path):
    _write_folder(tmp_path / "a", 5)
    _write_folder(tmp_path / "b", 4)
    (tmp_path / "a.csv").write_text("x,y\n" + "".join(f"{10 * i},0\n" for i in range(5)))
    (tmp_path / "b.csv").write_text("x,y\n" + "".join(f"{13 * i},1\n" for i in range(4)))
    pair = load_folders(reference_dir=tmp_path / "a", query_dir=tmp_path / "b",
                        reference_positions=tmp_path / "a.csv", query_positions=tmp_path / "b.csv",
                        tolerance_m=4.0)
    # query x = 0, 13, 26, 39 vs reference 0..40 step 10, within 4 m (y differs by 1 m).
    assert pair.ground_truth.nonzero().tolist() == [[0, 0], [1, 1], [3, 4]]
    # lat/lon: 0.0001 deg of latitude is about 11.1 m.
    (tmp_path / "a.csv").write_text("lat,lon\n" + "".join(f"{51 + 1e-4 * i},-1.3\n" for i in range(5)))
    (tmp_path / "b.csv").write_text("lat,lon\n" + "".join(f"{51 + 1e-4 * i},-1.3\n" for i in range(4)))
    pair = load_folders(reference_dir=tmp_path / "a", query_dir=tmp_path / "b",
                        reference_positions=tmp_path / "a.csv", query_positions=tmp_path / "b.csv",
                        tolerance_m=5.0)
    step = np.linalg.norm(pair.reference.positions_m[1] - pair.reference.positions_m[0])
    assert step == pytest.approx(11.12, abs=0.05)
    assert pair.ground_truth.nonzero().tolist() == [[i, i] for i in range(4)]


def test_folders_positions_wrong_length_and_nan(tmp_path):
    _write_folder(tmp_path / "a", 5)
    _write_folder(tmp_path / "b", 5)
    (tmp_path / "a.csv").write_text("x,y\n" + "".join(f"{i},0\n" for i in range(4)))
    (tmp_path / "b.csv").write_text("x,y\n" + "".join(f"{i},0\n" for i in range(5)))
    with pytest.raises(ValueError, match=r"a\.csv has 4 rows but its image folder has 5"):
        load_folders(reference_dir=tmp_path / "a", query_dir=tmp_path / "b",
                     reference_positions=tmp_path / "a.csv", query_positions=tmp_path / "b.csv",
                     tolerance_m=2.0)
    (tmp_path / "a.csv").write_text("x,y\n0,0\n1,nan\n2,0\n3,0\n4,0\n")
    with pytest.raises(ValueError, match="line 3: NaN"):
        load_folders(reference_dir=tmp_path / "a", query_dir=tmp_path / "b",
                     reference_positions=tmp_path / "a.csv", query_positions=tmp_path / "b.csv",
                     tolerance_m=2.0)


def test_corrupt_image_is_named(tmp_path):
    _write_folder(tmp_path / "a", 3)
    (tmp_path / "a" / "001.png").write_bytes(b"\x89PNG garbage")
    route = Route("a", frames=sorted((tmp_path / "a").iterdir()))
    route.image(0)
    with pytest.raises(ImageDecodeError, match="001.png"):
        route.image(1)


def test_route_rejects_nan_positions():
    frames = np.zeros((3, 4, 4, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="NaN"):
        Route("r", frames, positions_m=np.array([[0, 0], [np.nan, 1], [2, 2]]))
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        Route("r", frames, positions_m=np.zeros((2, 2)))


def test_folders_from_real_gardens_point(gardens_point_dir):
    pair = load_folders(reference_dir=gardens_point_dir / "day_left",
                        query_dir=gardens_point_dir / "night_right", tolerance_frames=2)
    assert len(pair.reference) == len(pair.query) == 200
    assert pair.query.frames[199].name == "Image199.jpg"
