"""Scales and tilings: hand-computed labels, metre tilings, Table 1 generator, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mspr_torch.scales import Scale, build_tilings, make_scales, scales_from_records


def test_frame_tiling_hand_computed():
    # 20 frames, size 6, 2 offsets: O_1 = 0, O_2 = 3 (Eq. 6).
    tilings = build_tilings([Scale(6, 2)], n_frames=20)
    assert [t.key for t in tilings] == ["s6_o1", "s6_o2"]
    assert [t.offset for t in tilings] == [0.0, 3.0]
    o1 = [0] * 6 + [1] * 6 + [2] * 6 + [3] * 2  # trailing partial field kept
    o2 = [0] * 3 + [1] * 6 + [2] * 6 + [3] * 5  # leading frames 0-2 form their own field
    assert tilings[0].labels.tolist() == o1
    assert tilings[1].labels.tolist() == o2
    assert [t.n_fields for t in tilings] == [4, 4]
    assert tilings[0].labels.dtype == torch.long


def test_fractional_frame_offsets():
    # size 6, 4 offsets: O = 0, 1.5, 3, 4.5; frame r is in field floor((r - O) / 6).
    tilings = build_tilings([Scale(6, 4)], n_frames=14)
    for t in tilings:
        raw = np.floor((np.arange(14) - t.offset) / 6).astype(int)
        expected = raw - raw.min()
        assert t.labels.tolist() == expected.tolist()
    assert tilings[1].labels.tolist()[:3] == [0, 0, 1]  # frames 0, 1 < 1.5 lead; frame 2 starts


def test_metre_tiling_by_distance():
    # Uneven spacing: fields are cut by distance, not by frame count.
    d = np.array([0.0, 1.0, 2.0, 9.0, 10.5, 11.0, 25.0, 26.0, 30.0])
    (t1, t2) = build_tilings([Scale(10.0, 2)], distance_m=d)
    assert t1.unit == "metres" and t1.offset == 0.0 and t2.offset == 5.0
    # o1: [0,10) [10,20) [20,30) [30,40) -> fields 0,0,0,0,1,1,2,2,3
    assert t1.labels.tolist() == [0, 0, 0, 0, 1, 1, 2, 2, 3]
    # o2: (-inf,5) [5,15) [15,25) empty, [25,35) -> empty field gets no index
    assert t2.labels.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    # distances are measured from the first frame
    (t3, _) = build_tilings([Scale(10.0, 2)], distance_m=d + 100.0)
    assert torch.equal(t3.labels, t1.labels)


def test_metre_equals_frames_for_unit_spacing():
    scales = [Scale(6, 4), Scale(12, 4)]
    a = build_tilings(scales, n_frames=50)
    b = build_tilings([Scale(6.0, 4), Scale(12.0, 4)], distance_m=np.arange(50.0))
    for x, y in zip(a, b):
        assert torch.equal(x.labels, y.labels)


def test_make_scales_table1():
    assert [s.size for s in make_scales(6, 2.0, 6)] == [6, 12, 24, 48, 96, 192]
    assert [s.size for s in make_scales(6, 2 ** 0.25, 6)] == [6, 7, 8, 10, 12, 14]
    assert [s.size for s in make_scales(6, 2 ** 0.5, 6)] == [6, 8, 12, 17, 24, 34]
    assert all(isinstance(s.size, int) and s.offsets == 4 for s in make_scales())
    assert [s.size for s in make_scales(6, 2.0, 5)] == [6, 12, 24, 48, 96]
    m = make_scales(2.5, 2 ** 0.5, 3, unit="metres")
    assert m[1].size == pytest.approx(2.5 * 2 ** 0.5)
    with pytest.raises(ValueError, match="strictly increasing"):
        make_scales(2, 2 ** 0.25, 3)  # 2, 2.38 -> 2, 2.83 -> 3: duplicate after rounding


def test_records_and_keys():
    scales = scales_from_records([{"size": 6, "offsets": 4}, {"size": 24.0, "offsets": 2}])
    assert scales == [Scale(6, 4), Scale(24, 2)]
    assert [t.key for t in build_tilings(scales, n_frames=30)] == [
        "s6_o1", "s6_o2", "s6_o3", "s6_o4", "s24_o1", "s24_o2"]
    with pytest.raises(ValueError, match="exactly the keys"):
        scales_from_records([{"size": 6, "offset": 4}])
    with pytest.raises(ValueError, match="integer"):
        scales_from_records([{"size": 6.5, "offsets": 4}])
    assert scales_from_records([{"size": 6.5, "offsets": 4}], unit="metres")[0].size == 6.5


def test_errors():
    with pytest.raises(ValueError, match="longer than the reference route"):
        build_tilings([Scale(6, 2), Scale(24, 2)], n_frames=20)
    with pytest.raises(ValueError, match="longer than the reference route"):
        build_tilings([Scale(50.0, 2)], distance_m=np.linspace(0, 40, 10))
    with pytest.raises(ValueError, match="offsets must be >= 1"):
        Scale(6, 0)
    with pytest.raises(ValueError, match="strictly increasing"):
        build_tilings([Scale(12, 2), Scale(6, 2)], n_frames=20)
    with pytest.raises(ValueError, match="strictly increasing"):
        build_tilings([Scale(6, 2), Scale(6, 4)], n_frames=20)
    with pytest.raises(ValueError, match="exactly one"):
        build_tilings([Scale(6, 2)])
    with pytest.raises(ValueError, match="non-decreasing"):
        build_tilings([Scale(1.0, 1)], distance_m=[0.0, 2.0, 1.0])
    with pytest.raises(ValueError, match="positive"):
        Scale(0, 2)
    # a scale exactly as long as the route is one field
    (t,) = build_tilings([Scale(20, 1)], n_frames=20)
    assert t.n_fields == 1
