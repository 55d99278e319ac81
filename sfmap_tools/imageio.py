"""Reading image files from sources and query folders, safely: regular files only (a FIFO or
a device would block the read forever), and the size read from the header and checked against a
pixel budget before anything is decoded (an 876 kB PNG can declare 30000 x 30000 pixels)."""

from __future__ import annotations

import stat
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["MAX_IMAGE_PIXELS", "header_pixels", "read_image"]

#: Images above this many pixels are refused unread (about 10000 x 10000).
MAX_IMAGE_PIXELS = 100_000_000


def _regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(path.stat().st_mode)
    except (OSError, ValueError):  # ValueError: a NUL byte in a name a source file gave
        return False


def header_pixels(path: Path) -> int:
    """Width x height from the image header, without decoding (0 when not readable)."""
    from PIL import Image

    if not _regular(path):
        return 0
    try:
        with Image.open(path) as image:
            return int(image.size[0]) * int(image.size[1])
    except (OSError, ValueError, Image.DecompressionBombError):
        return 0


def read_image(path: Path, flags: int = cv2.IMREAD_UNCHANGED,
               max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[NDArray[np.generic] | None, str]:
    """The decoded image (OpenCV ``flags``), or None and why: the reason a frame or query is
    dropped (``not a regular file``, ``above the pixel budget``, ``unreadable image``)."""
    if not _regular(path):
        return None, "not a regular file" if path.exists() else "image file missing"
    pixels = header_pixels(path)
    if pixels > max_pixels:
        return None, f"image is above the pixel budget ({pixels} > {max_pixels} pixels)"
    image = cv2.imread(str(path), flags)
    if image is None:
        return None, "unreadable image"
    return image, ""
