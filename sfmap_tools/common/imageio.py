"""Reading image files from sources and query folders, safely: regular files only (a FIFO or
a device would block the read forever), and the size read from the header and checked against a
pixel budget before anything is decoded (an 876 kB PNG can declare 30000 x 30000 pixels).

Every image is returned as displayed: its EXIF orientation applied (one rule for build, depth,
describe, localize and retrieve, see :mod:`sfmap_tools.common.orientation`)."""

from __future__ import annotations

import io
import os
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from .orientation import display_pixels
from .textio import listed_file

__all__ = ["MAX_IMAGE_PIXELS", "decode_image_bytes", "exif_capture_time", "exif_orientation",
           "header_pixels", "image_header", "read_image"]

_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)
#: Images above this many pixels are refused unread (about 10000 x 10000).
MAX_IMAGE_PIXELS = 100_000_000


#: The EXIF tag that says how stored pixels are turned for display.
ORIENTATION_TAG = 0x0112


def _header(source: Path | io.BytesIO) -> tuple[int, int, int]:
    """(width, height as stored, EXIF orientation 1..8) from the header, without decoding;
    (0, 0, 1) when unreadable."""
    from PIL import Image

    try:
        with Image.open(source) as image:
            orientation = image.getexif().get(ORIENTATION_TAG, 1)
            orientation = orientation if orientation in range(1, 9) else 1
            return int(image.size[0]), int(image.size[1]), int(orientation)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
        return 0, 0, 1


def image_header(source: Path | bytes) -> tuple[int, int, int]:
    """``(width, height, orientation)`` of an image file or its bytes: the size as stored and
    the EXIF orientation (1, upright, when it has none); ``(0, 0, 1)`` when unreadable."""
    if isinstance(source, bytes):
        return _header(io.BytesIO(source))
    return _header(source) if listed_file(source) else (0, 0, 1)


def header_pixels(path: Path) -> int:
    """Width x height from the image header, without decoding (0 when not readable)."""
    width, height, _ = image_header(path)
    return width * height


def exif_orientation(path: Path) -> int:
    """The image file's EXIF orientation (1, upright, when it has none or is unreadable)."""
    return image_header(path)[2]


#: EXIF tags of the capture time: the Exif IFD, DateTimeOriginal, its sub-seconds and offset.
_EXIF_IFD, _DATE_TIME_ORIGINAL, _SUBSEC_ORIGINAL, _OFFSET_ORIGINAL = 0x8769, 36867, 37521, 36881


def exif_capture_time(path: Path) -> tuple[int, bool] | None:
    """When a photo was taken, from its EXIF ``DateTimeOriginal`` (with sub-seconds): as
    nanoseconds since 1970-01-01 and whether that is UTC (the photo states its UTC offset) or
    the camera's local clock read as if it were UTC; None without a readable time."""
    from PIL import Image

    if not listed_file(path):
        return None
    try:
        with Image.open(path) as image:
            exif = image.getexif().get_ifd(_EXIF_IFD)
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
        return None
    stamp, subsec, offset = (exif.get(tag) for tag in (_DATE_TIME_ORIGINAL, _SUBSEC_ORIGINAL,
                                                        _OFFSET_ORIGINAL))
    try:
        moment = datetime.strptime(str(stamp).strip("\x00 "), "%Y:%m:%d %H:%M:%S")
        digits = "".join(ch for ch in str(subsec or "") if ch.isdigit())[:9]
        fraction = int(digits.ljust(9, "0")) if digits else 0
        shift = 0
        if offset:
            sign = -1 if str(offset).startswith("-") else 1
            hours, minutes = str(offset).strip("+-\x00 ").split(":")
            shift = sign * (int(hours) * 3600 + int(minutes) * 60)
    except (ValueError, TypeError):
        return None
    seconds = int((moment.replace(tzinfo=timezone.utc) - _EPOCH).total_seconds()) - shift
    return seconds * 10**9 + fraction, bool(offset)


def read_image(path: Path, flags: int = cv2.IMREAD_UNCHANGED,
               max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[NDArray[np.generic] | None, str]:
    """The decoded image (OpenCV ``flags``) as displayed, or None and why: the reason a frame
    or query is dropped (``not a regular file``, ``above the pixel budget``, ``unreadable
    image``)."""
    if not listed_file(path):
        return None, "not a regular file" if os.path.exists(path) else "image file missing"
    width, height, orientation = _header(path)
    pixels = width * height
    if pixels > max_pixels:
        return None, f"image is above the pixel budget ({pixels} > {max_pixels} pixels)"
    image = cv2.imread(str(path), flags | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        return None, "unreadable image"
    return display_pixels(image, orientation), ""


def decode_image_bytes(data: bytes, flags: int = cv2.IMREAD_COLOR,
                       max_pixels: int = MAX_IMAGE_PIXELS) -> NDArray[np.generic] | None:
    """Image file bytes decoded as :func:`read_image` decodes a file (None: unreadable)."""
    width, height, orientation = _header(io.BytesIO(data))
    if width * height > max_pixels:
        return None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags | cv2.IMREAD_IGNORE_ORIENTATION)
    return None if image is None else display_pixels(image, orientation)
