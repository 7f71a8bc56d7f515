"""The recipe behind ``localise.py``: stream a folder or video through a trained run.

Answers are printed as they come (``print_every``) and written to a CSV, one row per
frame, flushed after each; the CSV is written next to its final name and renamed when
the source ends, so a killed run leaves ``<name>.partial``, never a half file under the
final name.
"""

from __future__ import annotations

import csv
import logging
import os
from pathlib import Path

from omegaconf import DictConfig
from tqdm import tqdm

from mspr_torch.matmul import set_cpu_matmul
from mspr_torch.online.localiser import Localiser, StepResult
from mspr_torch.online.sources import open_source

log = logging.getLogger(__name__)

COLUMNS = ("frame", "name", "reference_index", "confidence", "accepted", "candidate", "scales",
           "agreeing_scales", "speed")


def localise(cfg: DictConfig) -> Path | None:
    """Localise every frame of ``cfg.source`` against the run ``cfg.checkpoint``.

    Returns:
        The answers CSV (``cfg.out``), or None when ``cfg.out`` is null.
    """
    set_cpu_matmul(str(cfg.get("cpu_matmul", "auto")))
    odometry = None
    source = open_source(cfg.source)
    if cfg.get("odometry"):
        from mspr_torch.data.odometry import read_odometry_csv

        if source.count is None:
            raise ValueError(f"odometry={cfg.odometry} needs a source with a known frame count, {source.path} has none")
        odometry = read_odometry_csv(cfg.odometry, source.count)
    loc = Localiser.from_checkpoint(cfg.checkpoint, device=str(cfg.device), threshold=cfg.get("threshold"),
                                    strict_frame_shape=bool(cfg.strict_frame_shape),
                                    distance_steps=odometry is not None,
                                    speed_search=cfg.get("speed_search"))
    log.info("localising %s %s (%s frames) against %d reference frames", source.kind, source.path,
             source.count if source.count is not None else "?", loc.n_reference_frames)
    out = None if cfg.get("out") in (None, "") else Path(cfg.out)
    live = None
    if cfg.get("live_plot"):
        live = LivePlot(loc.n_reference_frames, Path(cfg.live_plot), every=int(cfg.live_plot_every))
        log.info("live plot: %s (redrawn every %d frames)", live.path, live.every)
    partial = None if out is None else out.with_name(out.name + ".partial")
    writer = f = None
    if partial is not None:
        partial.parent.mkdir(parents=True, exist_ok=True)
        f = open(partial, "w", newline="", encoding="utf-8")
        writer = csv.writer(f)
        writer.writerow(COLUMNS)
    every = int(cfg.print_every)
    try:
        bar = tqdm(source, total=source.count, desc="localise", unit="frame", disable=not cfg.progress)
        for i, (name, image) in enumerate(bar):
            r = loc.step(image) if odometry is None else loc.step(image, odometry=float(odometry[i]))
            if writer is not None:
                writer.writerow(row(r, name))
                f.flush()
            if every and r.frame % every == 0:
                bar.write(describe(r, name))
            if live is not None:
                live.add(r)
    finally:
        if f is not None:
            f.close()
    if live is not None:
        live.close()
    if partial is not None:
        os.replace(partial, out)  # complete: now under its final name
        log.info("answers: %s", out)
    return out


def row(r: StepResult, name: str) -> list:
    """One CSV row of :data:`COLUMNS`."""
    return [r.frame, name, "" if r.index is None else r.index, f"{r.confidence:.6g}", int(r.accepted),
            r.candidate, " ".join(map(str, r.scales)), " ".join(map(str, r.agreeing_scales)),
            "" if r.speed is None else f"{r.speed:.3f}"]


def describe(r: StepResult, name: str) -> str:
    """One console line."""
    if r.candidate < 0:
        return f"frame {r.frame} ({name}): no answer yet"
    what = f"reference {r.index}" if r.index is not None else f"not confident (best {r.candidate})"
    return (f"frame {r.frame} ({name}): {what}, confidence {r.confidence:.3f}, scales "
            f"{list(r.scales)}, agreeing {list(r.agreeing_scales)}")


class LivePlot:
    """Matched reference frame against query frame, redrawn into a PNG every ``every`` frames.

    The file is replaced atomically, so an image viewer that reloads it shows the run live.
    """

    def __init__(self, n_ref: int, path: Path, every: int = 25) -> None:
        self.n_ref, self.path, self.every = n_ref, path, every
        self.frames: list[int] = []
        self.refs: list[int] = []
        self.accepted: list[bool] = []

    def add(self, r: StepResult) -> None:
        if r.candidate < 0:
            return
        self.frames.append(r.frame)
        self.refs.append(r.candidate)
        self.accepted.append(r.accepted)
        if len(self.frames) % self.every == 0:
            self.draw()

    def draw(self) -> None:
        from mspr_torch.eval.plots import plot_live_matches

        plot_live_matches(self.frames, self.refs, self.accepted, self.n_ref, self.path)

    def close(self) -> None:
        self.draw()
