"""Atomic file writes: the one way every module of the package writes a file.

Each writer goes to a temporary file with a unique name in the destination folder,
is flushed and fsync'ed, then moved over the destination with :func:`os.replace`
and the folder entry is fsync'ed. A reader, or a run killed half-way, therefore sees
either the old file or the complete new one, never a partial file, and two writers
of the same destination never share a temporary file (the last ``os.replace`` wins).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

#: Prefix of every temporary file, so leftovers of killed runs are easy to spot.
TEMP_PREFIX = "."
TEMP_SUFFIX = ".tmp"


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file next to ``path``; on success it replaces ``path`` atomically.

    If the body raises, the temporary file is removed and ``path`` is left as it was.

    Args:
        path: destination file; its folder is created if missing.
        mode: ``"w"`` (text, UTF-8, ``newline=""``) or ``"wb"``.

    Yields:
        The open temporary file.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{TEMP_PREFIX}{path.name}.", suffix=TEMP_SUFFIX)
    try:
        kwargs = {"encoding": "utf-8", "newline": ""} if mode == "w" else {}
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates 0600 files; keep the mode of the file replaced, else rw-r--r--
        os.chmod(tmp, path.stat().st_mode & 0o777 if path.exists() else 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_json(path: str | Path, obj: Any, **dump_kwargs: Any) -> None:
    """Write ``obj`` as JSON (``indent=2`` unless given) to ``path`` atomically."""
    dump_kwargs.setdefault("indent", 2)
    with atomic_open(path, "w") as f:
        json.dump(obj, f, **dump_kwargs)


def atomic_copy(src: str | Path, dst: str | Path) -> None:
    """Copy the file ``src`` over ``dst`` atomically (a unique temp copy, then ``os.replace``)."""
    with open(src, "rb") as fsrc, atomic_open(dst, "wb") as fdst:
        shutil.copyfileobj(fsrc, fdst, length=1 << 20)


def _fsync_dir(folder: Path) -> None:
    """Make the rename durable (best effort: not every platform can open a folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
