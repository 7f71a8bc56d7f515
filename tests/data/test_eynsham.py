"""The Eynsham loader on small fixtures imitating both distributed layouts."""

import cv2
import numpy as np
import pytest

from mspr_torch.data.eynsham import load_eynsham


def _kml(lonlat):
    coords = " ".join(f"{lon},{lat},0" for lon, lat in lonlat)
    return ("<?xml version='1.0'?>\n<kml><Document><Placemark><LineString>\n"
            f"<coordinates>{coords} </coordinates></LineString></Placemark></Document></kml>\n")


def _zenodo_fixture(root, n_pano=6, split=3):
    (root / "Eynsham" / "Images").mkdir(parents=True)
    (root / "Eynsham" / "Route_map").mkdir()
    # Loop 1 and loop 2 drive the same 3 places, ~11 m apart (1e-4 deg latitude).
    lonlat = [(-1.4, 51.75 + 1e-4 * (i % split)) for i in range(n_pano)] + [(0, 0), (0, 0)]
    (root / "Eynsham" / "Route_map" / "Eynsham.kml").write_text(_kml(lonlat))
    ts = 1_170_000_000
    for k in range(5 + 5 * n_pano):  # 5 leading files, then 5 tiles per panorama
        tile = np.full((8, 10, 3), 10 * (k % 5), dtype=np.uint8)  # grey stored as PPM
        cv2.imwrite(str(root / "Eynsham" / "Images" / f"grab_{ts + k}.ppm"), tile)
    return root


def test_zenodo_layout(tmp_path):
    _zenodo_fixture(tmp_path)
    pair = load_eynsham(data_dir=tmp_path, split_index=3, tolerance_m=5.0)
    assert (len(pair.reference), len(pair.query)) == (3, 3)
    # Each frame stitches the 5 tiles: 8 x 50, tile k has value 10 * k.
    img = pair.reference.image(0)
    assert img.shape == (8, 50, 3)
    assert [int(img[0, 10 * k, 0]) for k in range(5)] == [0, 10, 20, 30, 40]
    assert pair.ground_truth.nonzero().tolist() == [[0, 0], [1, 1], [2, 2]]
    assert pair.tolerance == {"metres": 5.0}


def test_zenodo_layout_single_tile_and_count_check(tmp_path):
    _zenodo_fixture(tmp_path)
    pair = load_eynsham(data_dir=tmp_path, split_index=3, tiles=[2], tolerance_m=40.0)
    assert pair.reference.image(1).shape == (8, 10, 3)
    assert int(pair.reference.image(1)[0, 0, 0]) == 20
    with pytest.raises(ValueError, match="GPS track has"):
        load_eynsham(data_dir=tmp_path, split_index=3, skip_leading_images=10)


def test_utm_folders_layout(tmp_path):
    for sub, north0 in (("database", 0.0), ("queries", 3.0)):
        d = tmp_path / "images" / "test" / sub
        d.mkdir(parents=True)
        for pano in range(4):
            for tile in range(5):
                name = f"@{600000 + 20 * pano:.2f}@{5730000 + north0:.2f}@30@U@51.7@-1.4@{pano:04d}@{tile}@@@@@@@.jpg"
                cv2.imwrite(str(d / name), np.full((6, 7, 3), tile, dtype=np.uint8))
    pair = load_eynsham(data_dir=tmp_path, tiles=[0, 4], tolerance_m=10.0)
    assert len(pair.reference) == len(pair.query) == 4
    assert pair.reference.image(0).shape == (6, 14, 3)
    assert pair.ground_truth.nonzero().tolist() == [[i, i] for i in range(4)]


def test_eynsham_wrong_layout_is_explained(tmp_path):
    (tmp_path / "something").mkdir()
    with pytest.raises(FileNotFoundError, match="neither layout found"):
        load_eynsham(data_dir=tmp_path)
