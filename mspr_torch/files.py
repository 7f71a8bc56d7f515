"""Atomic file writes: the one way every module of the package writes a file.

Each writer goes to a temporary file with a unique name in the destination folder,
is flushed and fsync'ed, then moved over the destination with :func:`os.replace`
and the folder entry is fsync'ed. A reader, or a run killed half-way, therefore sees
either the old file or the complete new one, never a partial file, and two writers
of the same destination never share a temporary file (the last ``os.replace`` wins).

A writer killed before its ``os.replace`` (SIGKILL, power loss) leaves its temporary
file behind: a hidden ``.<name>.<random>.tmp`` next to the destination, which no
reader takes for the output (:func:`is_temp_file`, :func:`leftover_temp_files`).

:func:`exclusive_dir_lock` keeps two runs out of one folder: the second gets a clear
error instead of interleaving its files with the first's.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

#: Prefix of every temporary file, so leftovers of killed runs are easy to spot.
TEMP_PREFIX = "."
TEMP_SUFFIX = ".tmp"
#: Name of the lock file :func:`exclusive_dir_lock` takes in a folder.
LOCK_NAME = ".lock"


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


def is_temp_file(path: str | Path) -> bool:
    """Whether ``path`` is named like a temporary file of :func:`atomic_open`."""
    name = Path(path).name
    return name.startswith(TEMP_PREFIX) and name.endswith(TEMP_SUFFIX) and name.count(".") >= 3


def leftover_temp_files(folder: str | Path, recursive: bool = True) -> list[Path]:
    """Temporary files of :func:`atomic_open` in ``folder``: writers killed before their
    ``os.replace`` (or still writing: only a folder's lock holder may delete them).

    Args:
        folder: where to look. recursive: also in sub-folders.

    Returns:
        The files, sorted; empty when the folder is missing.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    pattern = f"{TEMP_PREFIX}*{TEMP_SUFFIX}"
    found = folder.rglob(pattern) if recursive else folder.glob(pattern)
    return sorted(p for p in found if p.is_file() and is_temp_file(p))


def remove_leftover_temp_files(folder: str | Path, recursive: bool = True) -> list[Path]:
    """Delete :func:`leftover_temp_files` of ``folder``; call it only while holding
    :func:`exclusive_dir_lock` on the folder (another writer's live temporary file
    would be lost, and its ``os.replace`` would fail).

    Returns:
        The files removed.
    """
    removed = []
    for p in leftover_temp_files(folder, recursive):
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            removed.append(p)
    return removed


class DirLockedError(RuntimeError):
    """Another process holds the :func:`exclusive_dir_lock` of a folder."""


@contextlib.contextmanager
def exclusive_dir_lock(folder: str | Path, what: str = "run") -> Iterator[Path]:
    """Hold an exclusive lock on ``folder`` for the body, or fail at once.

    The lock is ``fcntl.flock`` on ``<folder>/.lock`` (created if missing, the folder
    too). It is released when the body ends, and by the kernel when the process dies,
    even by SIGKILL, so a killed run never leaves a stale lock behind. The holder's pid
    is written into the file for the error message of the next one. The lock file is
    never deleted: a process that deleted it could let a third lock a new file while
    a second still holds the old one.

    Locks are per open file: a process that takes the lock of a folder it already holds
    fails like any other. Not for network file systems without ``flock``.

    Args:
        folder: the folder to own (a run's output directory).
        what: what holds it, for the error message ("run", "evaluation").

    Yields:
        The lock file's path.

    Raises:
        DirLockedError (a RuntimeError): another process holds the lock; the message
            names the folder and the holder's pid.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    # No O_TRUNC: the file must not be emptied before the lock is ours (it names the holder).
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            holder = _read_holder(fd)
            if holder == str(os.getpid()):
                raise DirLockedError(f"{folder} is already locked by this process (lock {path})") from None
            raise DirLockedError(
                f"{folder} is in use by another {what} (pid {holder or 'unknown'}, lock {path}); "
                f"wait for it to finish or use another output directory"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield path
        finally:
            # Empty the file before unlocking, so that it never names a finished process.
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _read_holder(fd: int) -> str:
    """The pid written in a lock file, or "" (the holder may not have written it yet)."""
    try:
        return os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        return ""


def write_marked_block(path: str | Path, begin: str, end: str, body: str) -> None:
    """Put ``body`` between the marker lines ``begin`` and ``end`` of a text file, atomically.

    The markers and everything between them are replaced; a file without them gets the
    block appended. Used by the benchmarks that regenerate the README's tables.
    """
    path = Path(path)
    text = path.read_text()
    block = f"{begin}\n{body}\n{end}"
    if begin in text:
        text = re.sub(f"{re.escape(begin)}.*?{re.escape(end)}", lambda _: block, text, flags=re.S)
    else:
        text += f"\n{block}\n"
    with atomic_open(path) as f:
        f.write(text)
