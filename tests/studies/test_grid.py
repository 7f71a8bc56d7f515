"""The study grid: the paper's settings, and the ones too long for a route."""

from __future__ import annotations

import pytest

from mspr_torch.studies import infeasible_reason, study_settings


def test_settings_follow_the_paper_grid_and_infeasible_ones_are_named():
    st = study_settings([1, 6], [1, 5])
    assert [s.sizes for s in st] == [(6,), (6,), (6, 7, 8, 10, 12, 14), (6, 14, 34, 81, 192, 457)]
    assert st[1].ratio == pytest.approx(2**1.25)
    assert infeasible_reason(st[2], 200) is None
    assert infeasible_reason(st[3], 200) == "n/a (longest scale 457 > route length 200 frames)"
    with pytest.raises(ValueError, match="ratio exponents"):
        study_settings([1], [0])
