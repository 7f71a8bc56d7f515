"""The Eynsham loader on small fixtures imitating both distributed layouts."""

import cv2
import numpy as np
import pytest

from mspr_torch.data.eynsham import load_eynsham, read_kml_coordinates
from mspr_torch.data.geo import latlon_to_local_metres


KML_NS = "http://www.opengis.net/kml/2.2"
BASE_SEC = 1_151_598_468  # the archive's capture times (June 2006)


def _kml(lonlat, points=()):
    """A KML whose LineString is ``lonlat``; ``points`` become Point placemarks around it."""
    coords = " ".join(f"{lon},{lat},0" for lon, lat in lonlat)
    marks = [f"<Placemark><name>p{i}</name><Point><coordinates>{lon},{lat},0</coordinates>"
             f"</Point></Placemark>" for i, (lon, lat) in enumerate(points)]
    half = len(marks) // 2  # Points both before and after the route
    return (f"<?xml version='1.0'?>\n<kml xmlns='{KML_NS}'><Document>{''.join(marks[:half])}"
            "<Placemark><name>route</name><LineString><tessellate>1</tessellate>\n"
            f"<coordinates>\n{coords} </coordinates></LineString></Placemark>"
            f"{''.join(marks[half:])}</Document></kml>\n")


def _stamp(k):
    """Timestamp string of panorama k: about 0.6 s apart, as ``<sec>.<microseconds>``."""
    micro = 480_262 + 600_000 * k
    return f"{BASE_SEC + micro // 1_000_000}.{micro % 1_000_000:06d}"


def _tile_value(k, tile):
    """Grey level of tile ``tile`` of panorama k, so a frame shows which files it holds."""
    return 40 * tile + k


def _zenodo_fixture(root, n_pano=6, split=3, extra_trailing=0, lonlat=None, points=()):
    """Eynsham/ with 1 leading panorama, ``n_pano`` GPS-tagged ones, then ``extra_trailing``.

    Loop 1 and loop 2 drive the same ``split`` places, ~11 m apart (1e-4 deg latitude),
    unless ``lonlat`` gives the n_pano (lon, lat) positions. Tiles are 4 x 6 grey PPMs.
    """
    images = root / "Eynsham" / "Images"
    images.mkdir(parents=True)
    (root / "Eynsham" / "Route_map").mkdir()
    if lonlat is None:
        lonlat = [(-1.4, 51.75 + 1e-4 * (i % split)) for i in range(n_pano)]
    kml = _kml(list(lonlat) + [(0, 0), (0, 0)], points)  # 2 trailing entries without panorama
    (root / "Eynsham" / "Route_map" / "Eynsham.kml").write_text(kml)
    for k in range(1 + n_pano + extra_trailing):
        for tile in range(5):
            img = np.full((4, 6, 3), _tile_value(k, tile), dtype=np.uint8)
            cv2.imwrite(str(images / f"grab_{_stamp(k)}-{tile}.ppm"), img)
    return images


def _frame_tiles(route, i, tiles=(0, 1, 2, 3, 4)):
    """Grey level of each stitched tile of frame i (6 px wide each)."""
    img = route.image(i)
    return [int(img[0, 6 * j, 0]) for j in range(len(tiles))]


def test_zenodo_layout(tmp_path):
    _zenodo_fixture(tmp_path)
    pair = load_eynsham(data_dir=tmp_path, split_index=3, tolerance_m=5.0)
    assert (len(pair.reference), len(pair.query)) == (3, 3)
    # Each frame stitches the 5 tiles of one panorama: 4 x 30; the leading panorama is skipped.
    assert pair.reference.image(0).shape == (4, 30, 3)
    assert _frame_tiles(pair.reference, 0) == [_tile_value(1, t) for t in range(5)]
    assert pair.ground_truth.nonzero().tolist() == [[0, 0], [1, 1], [2, 2]]
    assert pair.tolerance == {"metres": 5.0}


def test_zenodo_layout_single_tile_and_count_check(tmp_path):
    _zenodo_fixture(tmp_path)
    pair = load_eynsham(data_dir=tmp_path, split_index=3, tiles=[2], tolerance_m=40.0)
    assert pair.reference.image(1).shape == (4, 6, 3)
    assert int(pair.reference.image(1)[0, 0, 0]) == _tile_value(2, 2)
    with pytest.raises(ValueError, match="GPS track has 6"):
        load_eynsham(data_dir=tmp_path, split_index=3, skip_leading_panoramas=2)
    with pytest.raises(ValueError, match="GPS track has 6"):  # the older count, in files
        load_eynsham(data_dir=tmp_path, split_index=3, skip_leading_images=10)


def test_zenodo_skip_leading_images_must_be_whole_panoramas(tmp_path):
    _zenodo_fixture(tmp_path, extra_trailing=1)
    pair = load_eynsham(data_dir=tmp_path, split_index=3, skip_leading_images=10)
    assert _frame_tiles(pair.reference, 0) == [_tile_value(2, t) for t in range(5)]
    with pytest.raises(ValueError, match="skip_leading_images=7 is not a whole number"):
        load_eynsham(data_dir=tmp_path, split_index=3, skip_leading_images=7)


def test_zenodo_groups_tiles_by_timestamp(tmp_path):
    # One panorama past the GPS track: ignored, and it lets a position-based count pass.
    _zenodo_fixture(tmp_path, n_pano=6, extra_trailing=1)
    pair = load_eynsham(data_dir=tmp_path, split_index=3, tiles=[4, 0, 2])
    routes = [pair.reference, pair.query]
    for k in range(1, 7):  # panorama k (1 = first GPS-tagged) is frame k - 1
        route, i = routes[(k - 1) // 3], (k - 1) % 3
        assert _frame_tiles(route, i, (4, 0, 2)) == [_tile_value(k, t) for t in (4, 0, 2)]
        assert route.frames[i][0].name == f"grab_{_stamp(k)}-4.ppm"
        assert route.timestamps_s[i] == pytest.approx(float(_stamp(k)), abs=1e-6)


def test_zenodo_missing_tile_names_the_panorama(tmp_path):
    images = _zenodo_fixture(tmp_path, n_pano=6, extra_trailing=2)
    gap = images / f"grab_{_stamp(3)}-2.ppm"
    gap.unlink()
    # Chunks of 5 in name order (the former grouping) now mix two panoramas from the gap
    # on, and enough files remain for a file-count check to pass.
    files = sorted(p.name for p in images.iterdir())[5:]
    chunk = files[10:15]  # the 3rd GPS-tagged chunk, where panorama 3 should be
    assert {n.split("-")[0] for n in chunk} == {f"grab_{_stamp(3)}", f"grab_{_stamp(4)}"}
    assert len(files) >= 6 * 5
    with pytest.raises(ValueError) as err:
        load_eynsham(data_dir=tmp_path, split_index=3)
    msg = str(err.value)
    assert f"panorama {_stamp(3)}" in msg
    assert f"grab_{_stamp(3)}-0.ppm" in msg and f"grab_{_stamp(3)}-4.ppm" in msg
    assert "missing tile(s) [2]" in msg and "expected exactly tiles 0..4" in msg
    assert _stamp(4) not in msg  # the complete neighbours are not blamed


def test_zenodo_extra_or_doubled_tile_is_rejected(tmp_path):
    images = _zenodo_fixture(tmp_path, extra_trailing=1)
    cv2.imwrite(str(images / f"grab_{_stamp(2)}-5.ppm"), np.zeros((4, 6, 3), np.uint8))
    with pytest.raises(ValueError, match=rf"panorama {_stamp(2)} .*-5\.ppm.*extra tile\(s\) \[5\]"):
        load_eynsham(data_dir=tmp_path, split_index=3)
    (images / f"grab_{_stamp(2)}-5.ppm").unlink()
    cv2.imwrite(str(images / f"grab_{_stamp(4)}-1.png"), np.zeros((4, 6, 3), np.uint8))
    doubled = rf"panorama {_stamp(4)} .*more than one file for tile\(s\) \[1\]"
    with pytest.raises(ValueError, match=doubled):
        load_eynsham(data_dir=tmp_path, split_index=3)
    # tiles_per_panorama is what each panorama is checked against.
    (images / f"grab_{_stamp(4)}-1.png").unlink()
    with pytest.raises(ValueError, match=r"extra tile\(s\) \[4\]; expected exactly tiles 0..3"):
        load_eynsham(data_dir=tmp_path, split_index=3, tiles=[0], tiles_per_panorama=4)


def test_zenodo_unrecognised_tile_name_is_named(tmp_path):
    images = _zenodo_fixture(tmp_path)
    cv2.imwrite(str(images / "grab_1151598999.ppm"), np.zeros((4, 6, 3), np.uint8))
    (images / "notes.txt").write_text("not an image: ignored")
    with pytest.raises(ValueError, match=r"grab_1151598999\.ppm: tile file name is not grab_"):
        load_eynsham(data_dir=tmp_path, split_index=3)


def test_kml_point_placemarks_are_ignored(tmp_path):
    lonlat = [(-1.4 + 1e-3 * i, 51.75 + 2e-3 * i) for i in range(6)]
    points = [(-1.3, 51.8), (-1.2, 51.9), (-1.1, 52.0)]  # own coordinates, far from the route
    _zenodo_fixture(tmp_path, lonlat=lonlat, points=points)
    kml = tmp_path / "Eynsham" / "Route_map" / "Eynsham.kml"
    assert kml.read_text().count("<coordinates>") == 4
    track = read_kml_coordinates(kml)
    np.testing.assert_allclose(track, [(lat, lon) for lon, lat in lonlat + [(0, 0), (0, 0)]])
    pair = load_eynsham(data_dir=tmp_path, split_index=3)
    lon, lat = np.array(lonlat).T
    expected = latlon_to_local_metres(lat, lon)
    np.testing.assert_allclose(pair.reference.positions_m, expected[:3])
    np.testing.assert_allclose(pair.query.positions_m, expected[3:])


def test_kml_without_linestring_names_the_file(tmp_path):
    kml = tmp_path / "route.kml"
    kml.write_text(f"<kml xmlns='{KML_NS}'><Document><Placemark><Point>"
                   "<coordinates>-1.4,51.75,0</coordinates></Point></Placemark></Document></kml>")
    no_route = r"route\.kml: expected one <LineString> \(the route\), found 0"
    with pytest.raises(ValueError, match=no_route):
        read_kml_coordinates(kml)
    kml.write_text("<kml><Document><LineString><coordinates>")  # truncated download
    with pytest.raises(ValueError, match=r"route\.kml: not a readable KML file"):
        read_kml_coordinates(kml)


def test_missing_folder_says_where_to_get_it(tmp_path):
    with pytest.raises(FileNotFoundError) as err:
        load_eynsham(data_dir=tmp_path / "eynsham")
    msg = str(err.value)
    assert "does not exist" in msg
    assert "Zenodo record 1243106" in msg and "https://zenodo.org/record/1243106" in msg
    assert "Images/" in msg and "Route_map/Eynsham.kml" in msg


def test_tolerance_25m_benchmark_convention(tmp_path):
    # 3 places 111 m apart; the second loop passes them 11 m, 33 m and 33 m off.
    ref = [(-1.4, 51.75 + 1e-3 * i) for i in range(3)]
    qry = [(lon, lat + off) for (lon, lat), off in zip(ref, (1e-4, 3e-4, 3e-4))]
    _zenodo_fixture(tmp_path, lonlat=ref + qry)
    papers = load_eynsham(data_dir=tmp_path, split_index=3)  # default: the papers' 40 m
    bench = load_eynsham(data_dir=tmp_path, split_index=3, tolerance_m=25.0)
    assert papers.tolerance == {"metres": 40.0} and bench.tolerance == {"metres": 25.0}
    assert papers.ground_truth.nonzero().tolist() == [[0, 0], [1, 1], [2, 2]]
    assert bench.ground_truth.nonzero().tolist() == [[0, 0]]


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
