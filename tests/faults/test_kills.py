"""Runs killed (SIGKILL, no chance to clean up) and runs racing each other.

* ``train.py`` killed mid-training resumes from ``heads/checkpoints/last.ckpt`` and
  ends with the metrics of an uninterrupted run, bit for bit (the trainer runs
  ``deterministic=True``, the anchor order is drawn from ``seed + epoch``, and the
  impostor candidates travel in the checkpoint);
* killed after training, before its completion marker, the rerun resumes the finished
  training without training again; killed during the final stage (heads published,
  outputs not or half written), the rerun skips training and writes a complete run;
* a truncated ``last.ckpt`` (a kill during Lightning's checkpoint copy) should be set
  aside and training restarted (expected to fail until ``train_heads`` does so);
* a writer killed in the middle of :func:`~mspr_torch.files.atomic_open`,
  :func:`~mspr_torch.files.atomic_write_json` or :func:`~mspr_torch.files.atomic_copy`
  leaves the destination as it was, and its temporary file is never taken for output;
* :func:`~mspr_torch.files.exclusive_dir_lock` keeps a second process out, naming the
  holder, and dies with its holder;
* two processes filling one feature cache entry at the same moment both succeed and
  leave one valid file.

Every run is a subprocess on a 200-frame demo route with 6 epochs; the feature cache is
shared by the runs of this module, so only the first one extracts features.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from mspr_torch.data import Route
from mspr_torch.features.extract import cache_key, cache_path, read_cache
from mspr_torch.features.pixels import PixelsBackbone
from mspr_torch.files import (
    LOCK_NAME,
    DirLockedError,
    atomic_write_bytes,
    exclusive_dir_lock,
    is_temp_file,
    leftover_temp_files,
    remove_leftover_temp_files,
)
from mspr_torch.paths import PROJECT_ROOT

#: Small enough for seconds per epoch on 2 CPU cores, long enough to be killed mid-way.
SMALL = [
    "dataset.n_frames=200",
    "trainer.max_epochs=6",
    "heads.patience=10",  # no early stop: every run trains the 6 epochs
    "trainer.enable_progress_bar=false",
    "eval.plots=false",
    "~methods.seqslam",
]
MAX_EPOCHS = 6
#: Outputs of a complete run (eval.plots=false).
RUN_OUTPUTS = ("metrics.json", "pr_curves.csv", "matches.csv", "table.md", "heads.ckpt")
RUN_TIMEOUT_S = 240
ENV = {**os.environ, "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1"}

#: Runs train.py's Hydra entry point with one stage stalled (MSPR_STALL_AT), so that a
#: kill lands in a known place: "heads_done" stalls when training has ended, before its
#: completion marker ``heads/heads_done.json``; "export" before any output is written;
#: "pr_curves" after metrics.json and before the other outputs. A marker file
#: (MSPR_STALL_MARKER) says the stall is reached; the stage goes on once the file
#: MSPR_STALL_RELEASE exists (if set; else after 10 minutes). It patches the names
#: ``recipes.export_run``, ``report.write_pr_curves_csv`` and ``training.train.atomic_write_json``:
#: if one is renamed, the run never stalls and the test fails saying so.
STALL_DRIVER = textwrap.dedent("""
    import os, pathlib, time
    import mspr_torch.pipeline.recipes as recipes
    import mspr_torch.report as report
    import mspr_torch.training.train as training

    def stalled(fn):
        def wrapper(*args, **kwargs):
            pathlib.Path(os.environ["MSPR_STALL_MARKER"]).touch()
            release = os.environ.get("MSPR_STALL_RELEASE")
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline and not (release and os.path.exists(release)):
                time.sleep(0.05)
            return fn(*args, **kwargs)
        return wrapper

    where = os.environ["MSPR_STALL_AT"]
    if where == "heads_done":
        write_json = training.atomic_write_json
        stalled_write = stalled(write_json)

        def write_marker_last(path, obj, **kwargs):
            chosen = stalled_write if pathlib.Path(path).name == "heads_done.json" else write_json
            return chosen(path, obj, **kwargs)

        training.atomic_write_json = write_marker_last
    elif where == "export":
        recipes.export_run = stalled(recipes.export_run)
    elif where == "pr_curves":
        report.write_pr_curves_csv = stalled(report.write_pr_curves_csv)
    else:
        raise SystemExit(f"unknown MSPR_STALL_AT={where}")
    import runpy
    runpy.run_path("train.py", run_name="__main__")  # as `python train.py`: Hydra finds conf/ beside it
""")


def stall_env(tmp_path: Path, at: str) -> tuple[dict, Path, Path]:
    """Environment of a run stalled at ``at``; (env, marker reached, file that releases it)."""
    marker, release = tmp_path / f"stalled-{at}", tmp_path / f"release-{at}"
    env = {**ENV, "MSPR_STALL_AT": at, "MSPR_STALL_MARKER": str(marker), "MSPR_STALL_RELEASE": str(release)}
    return env, marker, release


# ----------------------------------------------------------------------------- helpers

def train_args(out: Path, cache: Path) -> list[str]:
    """Overrides of one small run into ``out`` (Hydra's own files beside it, not in the project)."""
    return [*SMALL, f"paths.output_dir={out}", f"paths.cache_dir={cache}",
            f"hydra.run.dir={out.parent / (out.name + '-hydra')}"]


def start(args: list[str], log: Path, env: dict | None = None,
          script: list[str] | None = None) -> subprocess.Popen:
    """Start ``python train.py ARGS`` (or ``python SCRIPT ARGS``), output to ``log``."""
    cmd = [sys.executable, *(script or ["train.py"]), *args]
    with log.open("w") as f:  # the child keeps its own descriptor
        return subprocess.Popen(cmd, cwd=PROJECT_ROOT, env=env or ENV, stdout=f,
                                stderr=subprocess.STDOUT)


def finish(proc: subprocess.Popen, log: Path) -> str:
    """Wait for a run, assert it succeeded, return its output."""
    rc = proc.wait(timeout=RUN_TIMEOUT_S)
    text = log.read_text()
    assert rc == 0, text[-4000:]
    return text


def run(args: list[str], log: Path) -> str:
    """One run to completion; its output."""
    return finish(start(args, log), log)


def wait_for(cond, proc: subprocess.Popen, what: str, timeout_s: float = 120.0) -> None:
    """Poll ``cond()`` every 20 ms until true; fail if ``proc`` ends first or time runs out."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if proc.poll() is not None:
            pytest.fail(f"the run ended (rc {proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.02)


def sigkill(proc: subprocess.Popen) -> None:
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL


def methods(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())["methods"]


def head_weights(out: Path) -> torch.Tensor:
    return torch.load(out / "heads.ckpt", map_location="cpu", weights_only=False)["state_dict"]["bank.L"]


def checkpoint_epoch(path: Path) -> int:
    return int(torch.load(path, map_location="cpu", weights_only=False)["epoch"])


def assert_complete_run(out: Path) -> None:
    """Every output of a run is there and whole, and no temporary file is left among them."""
    for name in RUN_OUTPUTS:
        assert (out / name).stat().st_size > 0, name
    json.loads((out / "metrics.json").read_text())  # parses: whole
    assert (out / "pr_curves.csv").read_text().splitlines()[0] == "method,threshold,precision,recall"
    assert leftover_temp_files(out, recursive=False) == []


def python_child(code: str, *args: str) -> subprocess.Popen:
    """A Python child running ``code`` with ``args``; stdout and stderr piped, text."""
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args], cwd=PROJECT_ROOT,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def read_ready(proc: subprocess.Popen) -> str:
    """The child's first stdout line (it prints one when it reached the point to kill it at)."""
    line = proc.stdout.readline()
    if not line:
        proc.wait(timeout=30)
        pytest.fail(f"child ended early (rc {proc.returncode}): {proc.stderr.read()[-3000:]}")
    return line.strip()


# ----------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("feature-cache")


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory, shared_cache) -> Path:
    """The uninterrupted run every killed run must reproduce (it also fills the cache)."""
    out = tmp_path_factory.mktemp("runs") / "uninterrupted"
    run(train_args(out, shared_cache), out.parent / "uninterrupted.log")
    return out


# ------------------------------------------------------------------ kills of train.py

def test_sigkill_mid_training_resumes_to_identical_metrics(reference_run, shared_cache, tmp_path):
    out = tmp_path / "killed"
    last = out / "heads" / "checkpoints" / "last.ckpt"
    proc = start(train_args(out, shared_cache), tmp_path / "first.log")
    # last.ckpt appears at the end of the first epoch, while the later epochs still run
    wait_for(last.is_file, proc, "the first epoch's last.ckpt")
    sigkill(proc)
    killed_at = checkpoint_epoch(last)
    assert killed_at < MAX_EPOCHS - 1, "killed after training ended: nothing left to resume"
    assert not (out / "heads" / "heads_done.json").exists()
    assert not (out / "metrics.json").exists()

    log = run(train_args(out, shared_cache), tmp_path / "rerun.log")
    assert f"resuming head training from {last}" in log
    # the rerun trained only the epochs after the checkpoint's
    assert f"epoch {killed_at}:" not in log and f"epoch {MAX_EPOCHS - 1}:" in log
    assert checkpoint_epoch(last) == MAX_EPOCHS - 1
    assert_complete_run(out)
    # Bit-identical, not approximately equal: a resumed run is the same computation.
    assert methods(out) == methods(reference_run)
    assert torch.equal(head_weights(out), head_weights(reference_run))


@pytest.mark.parametrize("stall_at,written", [
    ("export", ()),                  # heads.ckpt published, no output yet
    ("pr_curves", ("metrics.json",)),  # killed half-way through the outputs
])
def test_sigkill_in_the_final_stage_then_rerun_completes_the_run(
    reference_run, shared_cache, tmp_path, stall_at, written
):
    out = tmp_path / "killed"
    env, marker, _ = stall_env(tmp_path, stall_at)
    proc = start(train_args(out, shared_cache), tmp_path / "first.log", env=env, script=["-c", STALL_DRIVER])
    wait_for(marker.exists, proc, f"the stall at {stall_at}")
    sigkill(proc)
    assert (out / "heads.ckpt").is_file()
    assert sorted(n for n in RUN_OUTPUTS if n != "heads.ckpt" and (out / n).exists()) == sorted(written)

    log = run(train_args(out, shared_cache), tmp_path / "rerun.log")
    assert "heads already trained in" in log, "the rerun must reuse the finished training"
    assert_complete_run(out)
    assert methods(out) == methods(reference_run)


def test_sigkill_before_the_completion_marker_resumes_the_finished_training(
    reference_run, shared_cache, tmp_path
):
    # training ended and last.ckpt holds the final epoch, but heads_done.json is missing
    out = tmp_path / "killed"
    env, marker, _ = stall_env(tmp_path, "heads_done")
    proc = start(train_args(out, shared_cache), tmp_path / "first.log", env=env, script=["-c", STALL_DRIVER])
    wait_for(marker.exists, proc, "the end of training")
    sigkill(proc)
    last = out / "heads" / "checkpoints" / "last.ckpt"
    assert checkpoint_epoch(last) == MAX_EPOCHS - 1
    assert not (out / "heads" / "heads_done.json").exists() and not (out / "heads.ckpt").exists()

    log = run(train_args(out, shared_cache), tmp_path / "rerun.log")
    assert f"resuming head training from {last}" in log
    assert "epoch " not in log.split("resuming head training", 1)[1].split("max_epochs", 1)[0], \
        "a finished training must not train again"
    done = json.loads((out / "heads" / "heads_done.json").read_text())
    assert Path(done["best"]).parent == last.parent, "the best checkpoint of this run, not another's"
    assert_complete_run(out)
    assert methods(out) == methods(reference_run)


def test_truncated_resume_point_is_set_aside_and_training_restarts(reference_run, shared_cache, tmp_path):
    # The state a kill during a non-atomic checkpoint copy leaves: half a last.ckpt, no marker.
    out = tmp_path / "damaged"
    last = out / "heads" / "checkpoints" / "last.ckpt"
    last.parent.mkdir(parents=True)
    raw = (reference_run / "heads" / "checkpoints" / "last.ckpt").read_bytes()
    last.write_bytes(raw[: len(raw) // 2])
    proc = start(train_args(out, shared_cache), tmp_path / "rerun.log")
    rc = proc.wait(timeout=RUN_TIMEOUT_S)
    log = (tmp_path / "rerun.log").read_text()
    assert rc == 0, log[-3000:]
    assert any("WARNING" in line and str(last) in line for line in log.splitlines()), \
        "the damaged resume point must be named"
    assert methods(out) == methods(reference_run)


def test_second_run_into_a_busy_output_dir_refuses(reference_run, shared_cache, tmp_path):
    out = tmp_path / "busy"
    # the first run waits before its outputs until the second has tried: a sure overlap
    env, marker, release = stall_env(tmp_path, "export")
    first = start(train_args(out, shared_cache), tmp_path / "first.log", env=env, script=["-c", STALL_DRIVER])
    wait_for(marker.exists, first, "the first run's last stage")
    assert (out / LOCK_NAME).read_text().strip() == str(first.pid)
    second = start(train_args(out, shared_cache), tmp_path / "second.log")
    assert second.wait(timeout=RUN_TIMEOUT_S) != 0
    refused = (tmp_path / "second.log").read_text()
    assert f"{out} is in use by another run (pid {first.pid}" in refused
    release.touch()
    finish(first, tmp_path / "first.log")
    assert_complete_run(out)
    assert methods(out) == methods(reference_run)


# ------------------------------------------------------------- kills of atomic writers

ATOMIC_OPEN_CHILD = """
    import sys, time
    from mspr_torch.files import atomic_open
    with atomic_open(sys.argv[1], "wb") as f:
        f.write(b"N" * (8 << 20))
        f.flush()
        print("written", flush=True)
        time.sleep(600)
"""

ATOMIC_JSON_CHILD = """
    import sys, time
    from mspr_torch.files import atomic_write_json

    class Stall:  # json.dump reaches it after writing the list before it
        pass

    def stall(obj):
        print("written", flush=True)
        time.sleep(600)

    atomic_write_json(sys.argv[1], {"values": list(range(200_000)), "last": Stall()}, default=stall)
"""

ATOMIC_COPY_CHILD = """
    import sys
    from mspr_torch.files import atomic_copy
    print("copying", flush=True)
    atomic_copy(sys.argv[2], sys.argv[1])  # src: a pipe that never ends
"""


@pytest.mark.parametrize("previous", [b'{"complete": "old content"}', None])
@pytest.mark.parametrize("writer", ["atomic_open", "atomic_write_json"])
def test_writer_killed_mid_write_leaves_the_previous_file(tmp_path, writer, previous):
    dst = tmp_path / "out.json"
    if previous is not None:
        dst.write_bytes(previous)
    child = python_child(ATOMIC_OPEN_CHILD if writer == "atomic_open" else ATOMIC_JSON_CHILD, str(dst))
    assert read_ready(child) == "written"
    temps = leftover_temp_files(tmp_path)
    assert len(temps) == 1 and temps[0].stat().st_size > 0, "the write must be under way when killed"
    sigkill(child)
    assert_killed_write_left_no_output(dst, previous, temps[0])


def test_copy_killed_mid_copy_leaves_the_previous_file(tmp_path):
    dst, src = tmp_path / "heads.ckpt", tmp_path / "source.pipe"
    previous = b"previous checkpoint"
    dst.write_bytes(previous)
    os.mkfifo(src)
    child = python_child(ATOMIC_COPY_CHILD, str(dst), str(src))
    assert read_ready(child) == "copying"
    fd = open_fifo_for_writing(src, child)
    try:
        # one whole block of the copy (it reads 1 MiB at a time); the pipe stays open, so
        # the copy then waits for the rest
        block = b"C" * (1 << 20)
        view = memoryview(block)
        while view:
            view = view[os.write(fd, view):]
        wait_for(lambda: sum(p.stat().st_size for p in leftover_temp_files(tmp_path)) == len(block),
                 child, "the copy's first block", timeout_s=30)
        temp = leftover_temp_files(tmp_path)[0]
        sigkill(child)
    finally:
        os.close(fd)
    assert_killed_write_left_no_output(dst, previous, temp)


def open_fifo_for_writing(path: Path, reader: subprocess.Popen, timeout_s: float = 30.0) -> int:
    """Open a FIFO for writing once ``reader`` opened it (non-blocking tries: never hang)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
            os.set_blocking(fd, True)
            return fd
        except OSError:  # ENXIO: no reader yet
            if reader.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"the copying child never opened {path}")
            time.sleep(0.02)


def assert_killed_write_left_no_output(dst: Path, previous: bytes | None, temp: Path) -> None:
    """After a writer of ``dst`` was killed: ``dst`` as before, the temp file recognisable
    as one (hidden, not matching the output's name), and the next write succeeding."""
    if previous is None:
        assert not dst.exists()
    else:
        assert dst.read_bytes() == previous
    assert temp.exists() and is_temp_file(temp), "SIGKILL leaves the temp file: nothing can remove it"
    assert temp.name.startswith(".") and not temp.name.endswith(dst.suffix)
    assert list(dst.parent.glob(f"*{dst.suffix}")) == ([dst] if previous is not None else [])
    atomic_write_bytes(dst, b"new complete content")
    assert dst.read_bytes() == b"new complete content"
    # the lock holder of the folder may sweep what killed writers left
    assert remove_leftover_temp_files(dst.parent) == [temp]
    assert leftover_temp_files(dst.parent) == []


# --------------------------------------------------------------------- the folder lock

LOCK_HOLDER = """
    import sys, time
    from mspr_torch.files import exclusive_dir_lock
    with exclusive_dir_lock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(600)
"""

LOCK_TAKER = """
    import sys
    from mspr_torch.files import exclusive_dir_lock
    with exclusive_dir_lock(sys.argv[1]):
        print("locked", flush=True)
"""


def test_second_process_is_refused_the_lock_with_the_holder_named(tmp_path):
    folder = tmp_path / "run"
    holder = python_child(LOCK_HOLDER, str(folder))
    try:
        assert read_ready(holder) == "locked"
        taker = python_child(LOCK_TAKER, str(folder))
        out, err = taker.communicate(timeout=60)
        assert taker.returncode != 0 and out == ""
        assert "DirLockedError" in err
        assert f"{folder} is in use by another run (pid {holder.pid}" in err
        # this process is refused alike, with the same message
        with pytest.raises(RuntimeError, match=f"pid {holder.pid}"):
            with exclusive_dir_lock(folder):
                pass
        # the kernel drops a killed holder's lock: no stale lock to clear by hand
        sigkill(holder)
        taker = python_child(LOCK_TAKER, str(folder))
        out, err = taker.communicate(timeout=60)
        assert (taker.returncode, out.strip()) == (0, "locked"), err
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()


def test_lock_is_released_when_the_body_raises_and_names_its_own_holder(tmp_path):
    with pytest.raises(KeyError):
        with exclusive_dir_lock(tmp_path):
            assert (tmp_path / LOCK_NAME).read_text().strip() == str(os.getpid())
            raise KeyError("body failed")
    assert (tmp_path / LOCK_NAME).read_text() == "", "a free lock names no holder"
    with exclusive_dir_lock(tmp_path):
        with pytest.raises(DirLockedError, match="already locked by this process"):
            with exclusive_dir_lock(tmp_path):
                pass


# ------------------------------------------------- concurrent writers of one cache entry

CACHE_WRITER = """
    import contextlib, os, pathlib, sys, time
    import numpy as np
    import torch
    import mspr_torch.features.extract as extract
    from mspr_torch.data import Route
    from mspr_torch.features.pixels import PixelsBackbone

    cache, meeting, result = (pathlib.Path(a) for a in sys.argv[1:4])
    real_open = extract.atomic_open

    @contextlib.contextmanager
    def meet_then_replace(path, mode="w"):
        # Both writers hold a finished temp file before either replaces the entry:
        # the closest race two processes can run.
        with real_open(path, mode) as f:
            yield f
            (meeting / str(os.getpid())).touch()
            deadline = time.monotonic() + 60
            while len(list(meeting.iterdir())) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)

    extract.atomic_open = meet_then_replace
    frames = np.random.default_rng(0).integers(0, 256, (64, 24, 32, 3), dtype=np.uint8)
    feats = extract.extract_features(Route("shared", frames=frames), PixelsBackbone(image_size=(12, 16)),
                                     cache_dir=cache, progress=False)
    torch.save(feats, result)
"""


def test_two_processes_filling_one_cache_entry_both_succeed(tmp_path):
    cache, meeting = tmp_path / "cache", tmp_path / "meeting"
    meeting.mkdir()
    children = [python_child(CACHE_WRITER, str(cache), str(meeting), str(tmp_path / f"feats{i}.pt"))
                for i in range(2)]
    for child in children:
        _, err = child.communicate(timeout=180)
        assert child.returncode == 0, err[-3000:]
    assert len(list(meeting.iterdir())) == 2, "both processes must have written the entry"
    a, b = (torch.load(tmp_path / f"feats{i}.pt") for i in range(2))
    assert torch.equal(a, b)
    # one entry, whole, equal to both results; no temp file left
    frames = np.random.default_rng(0).integers(0, 256, (64, 24, 32, 3), dtype=np.uint8)
    route, backbone = Route("shared", frames=frames), PixelsBackbone(image_size=(12, 16))
    key, _ = cache_key(route, backbone)
    path = cache_path(cache, route, backbone, key)
    assert sorted(p.name for p in cache.iterdir()) == [path.name]
    assert torch.equal(read_cache(path, key=key, shape=tuple(a.shape)), a)
