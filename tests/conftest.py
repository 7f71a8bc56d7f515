"""Shared fixtures: the real-data root and small helpers."""

from __future__ import annotations

from pathlib import Path

import pytest

from mspr_torch.paths import data_root

DATA_ROOT = data_root()
GARDENS_POINT_DIR = DATA_ROOT / "gardens_point_walking" / "GardensPointWalking"
CORRIDOR_DIR = DATA_ROOT / "corridor"


def require(path: Path) -> Path:
    """Skip (with the reason) when a real dataset folder is missing."""
    if not path.exists():
        pytest.skip(f"real dataset not found at {path} (set MSPR_DATA_DIR)")
    return path


@pytest.fixture(scope="session")
def gardens_point_dir() -> Path:
    return require(GARDENS_POINT_DIR)


@pytest.fixture(scope="session")
def corridor_dir() -> Path:
    return require(CORRIDOR_DIR)
