"""The study table: its columns, and how a row is written to study.csv."""

from __future__ import annotations

import dataclasses
import math

import pytest

from mspr_torch.studies import STUDY_COLUMNS, StudyRow


def test_columns_are_the_row_fields_in_order_and_each_appears_once():
    assert STUDY_COLUMNS == tuple(f.name for f in dataclasses.fields(StudyRow))
    assert len(set(STUDY_COLUMNS)) == len(STUDY_COLUMNS)
    assert STUDY_COLUMNS[:4] == ("count", "ratio", "sizes", "method")
    assert STUDY_COLUMNS[-1] == "status"


def test_csv_row_writes_sizes_joined_and_nan_as_empty():
    row = StudyRow(count=2, ratio=2.0, ratio_k=4, sizes=(6, 12), method="m", status="ok", auc=0.5)
    cells = dict(zip(STUDY_COLUMNS, row.csv_row()))
    assert cells["sizes"] == "6;12"
    assert cells["auc"] == "0.5" and cells["r100p"] == "" and cells["n_queries"] == "0"
    assert row.ok and not math.isnan(row.auc)
    with pytest.raises(TypeError):
        StudyRow(2, 2.0, (6, 12), "m")  # keyword-only: a row names every value it sets
