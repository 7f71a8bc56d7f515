"""Where real datasets live: ``$MSPR_DATA_DIR`` or ``../shared/data`` beside the project."""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent


def data_root() -> Path:
    """Root folder of the real datasets.

    Returns:
        ``$MSPR_DATA_DIR`` when set, else ``<project>/../shared/data``.
    """
    env = os.environ.get("MSPR_DATA_DIR")
    if env:
        return Path(env).expanduser().resolve()
    return (PROJECT_ROOT.parent / "shared" / "data").resolve()
