"""Camera frames for the streaming localiser: an image folder or a video file, in order."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mspr_torch.data.images import list_images, load_image

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


@dataclass(frozen=True)
class FrameSource:
    """Frames of a folder (natural name order) or a video file.

    Attributes:
        path: the folder or file. kind: "folder" or "video".
        count: frames it holds (a video's count is its container's, may be approximate).
    """

    path: Path
    kind: str
    count: int | None

    def __iter__(self) -> Iterator[tuple[str, np.ndarray]]:
        """(name, (H, W, 3) uint8 RGB) per frame: the file name, or the video frame number."""
        if self.kind == "folder":
            for p in list_images(self.path):
                yield p.name, load_image(p)
            return
        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                yield str(i), cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
                i += 1
        finally:
            cap.release()


def open_source(path: str | Path) -> FrameSource:
    """An image folder or a video file; FileNotFoundError / ValueError naming the path."""
    path = Path(path).expanduser()
    if path.is_dir():
        return FrameSource(path, "folder", len(list_images(path)))
    if not path.is_file():
        raise FileNotFoundError(f"source {path}: no such image folder or video file")
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"source {path}: expected an image folder or a video file ({', '.join(VIDEO_SUFFIXES)})")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise ValueError(f"source {path}: OpenCV cannot open this video file")
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()
    return FrameSource(path, "video", count if count > 0 else None)
