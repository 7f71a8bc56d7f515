"""Image decoding with errors that name the file."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")


class ImageDecodeError(ValueError):
    """An image file is missing or does not decode."""


def load_image(path: str | Path) -> np.ndarray:
    """Decode one image file as RGB.

    Args:
        path: image file.

    Returns:
        (H, W, 3) uint8 RGB array.

    Raises:
        ImageDecodeError: the file is missing, unreadable, empty or not a decodable image.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageDecodeError(f"image file not found: {path}")
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except OSError as err:  # permissions, I/O errors: name the file like a decoding failure
        raise ImageDecodeError(f"could not read image {path}: {err.strerror or err}") from err
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None:
        raise ImageDecodeError(
            f"could not decode image {path} ({data.size} bytes): expected a readable "
            f"image file ({', '.join(IMAGE_SUFFIXES)})"
        )
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def list_images(folder: str | Path) -> list[Path]:
    """Image files of a folder, sorted by name (natural order for numbered files).

    Raises:
        FileNotFoundError: the folder is missing or holds no image.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder not found: {folder}")
    named = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
    files = [p for p in named if p.is_file()]
    if len(files) < len(named):
        # a folder named like an image, or a dangling link: dropping it shifts the frame
        # order, so say which
        skipped = sorted(str(p.name) for p in set(named) - set(files))
        log.warning("image folder %s: skipping %d entries that are not files: %s",
                    folder, len(skipped), ", ".join(skipped[:5]) + (" ..." if len(skipped) > 5 else ""))
    if not files:
        raise FileNotFoundError(
            f"image folder {folder} holds no image (looked for {', '.join(IMAGE_SUFFIXES)})"
        )
    return sorted(files, key=natural_key)


def natural_key(path: Path) -> tuple:
    """Sort key that orders ``img2.jpg`` before ``img10.jpg``."""
    import re

    parts = re.split(r"(\d+)", path.name)
    return tuple(int(p) if p.isdigit() else p.lower() for p in parts)
