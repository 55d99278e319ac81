"""Blob codecs: baseline JPEG images, 16-bit PNG depth grids and 8-bit PNG depth sigmas.

Depth (spec DEPTH): metric z-depth along the optical axis, stored as ``uint16`` counts of
``depth_unit_m`` metres (default 0.01 m, so at most 655.34 m). Count 0 means invalid. Values that
are not finite, not positive, or too large for 16 bits become 0 (invalid); they never wrap.

Depth uncertainty (spec DEPTH-5, since 1.2): the relative 1-sigma uncertainty ``sigma_z / z``
of each cell as ``uint8`` counts of ``SIGMA_UNIT`` (0.001), so 1..254 mean 0.001..0.254 and
255 means "0.255 or more"; 0 means unknown.
"""

from __future__ import annotations

import io
import struct
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from PIL import Image

__all__ = [
    "DEFAULT_DEPTH_UNIT_M",
    "DEFAULT_JPEG_QUALITY",
    "MAX_DEPTH_COUNT",
    "SIGMA_UNIT",
    "counts_to_depth",
    "counts_to_sigma",
    "decode_depth_png",
    "decode_jpeg",
    "decode_sigma_png",
    "depth_to_counts",
    "encode_depth_png",
    "encode_jpeg",
    "encode_sigma_png",
    "jpeg_size",
    "png_header",
    "sigma_to_counts",
]

DEFAULT_JPEG_QUALITY = 60
DEFAULT_DEPTH_UNIT_M = 0.01
MAX_DEPTH_COUNT = 65535
#: Relative depth sigma per count of a depth-sigma grid (DEPTH-5).
SIGMA_UNIT = 0.001
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Largest image a reader decodes (pixels); protects against decompression bombs in JPEG/PNG.
MAX_DECODED_PIXELS = 64_000_000


def encode_jpeg(image: ArrayLike, quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """Baseline JPEG bytes of an ``(H, W)`` grey or ``(H, W, 3)`` RGB ``uint8`` image."""
    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim not in (2, 3) or (
            array.ndim == 3 and array.shape[2] != 3):
        raise ValueError(f"expected uint8 (H, W) or (H, W, 3) image, got {array.dtype} {array.shape}")
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="JPEG", quality=int(quality), progressive=False)
    return buffer.getvalue()


def _open_bounded(data: bytes) -> Image.Image:
    image = Image.open(io.BytesIO(data))
    width, height = image.size
    if width * height > MAX_DECODED_PIXELS:
        raise ValueError(f"image of {width}x{height} exceeds the decode limit")
    return image


def decode_jpeg(data: bytes) -> NDArray[np.uint8]:
    """Decode JPEG bytes to an ``(H, W)`` or ``(H, W, 3)`` ``uint8`` array (RGB order)."""
    image = _open_bounded(data)
    if image.format != "JPEG":
        raise ValueError(f"not a JPEG stream (found {image.format})")
    image.load()
    if image.mode not in ("L", "RGB"):
        image = image.convert("RGB")
    return np.asarray(image)


def jpeg_size(data: bytes) -> tuple[int, int]:
    """``(width, height)`` from a JPEG header without decoding the pixels."""
    image = _open_bounded(data)
    if image.format != "JPEG":
        raise ValueError(f"not a JPEG stream (found {image.format})")
    return image.size


def depth_to_counts(depth_m: ArrayLike, unit_m: float = DEFAULT_DEPTH_UNIT_M) -> NDArray[np.uint16]:
    """Quantise metric depth to ``uint16`` counts; invalid or out-of-range values become 0."""
    if not unit_m > 0:
        raise ValueError(f"depth unit must be positive, got {unit_m}")
    depth = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        counts = np.rint(depth / unit_m)
    valid = np.isfinite(counts) & (counts >= 1) & (counts <= MAX_DEPTH_COUNT)
    return np.where(valid, counts, 0).astype(np.uint16)


def counts_to_depth(counts: ArrayLike, unit_m: float = DEFAULT_DEPTH_UNIT_M) -> NDArray[np.float32]:
    """Metric depth (float32) from ``uint16`` counts; invalid cells (0) become NaN."""
    counts = np.asarray(counts)
    depth = counts.astype(np.float32) * np.float32(unit_m)
    depth[counts == 0] = np.nan
    return depth


def encode_depth_png(counts: ArrayLike) -> bytes:
    """16-bit greyscale PNG bytes of an ``(H, W)`` ``uint16`` count grid."""
    return _encode_grey_png(counts, np.uint16)


def _encode_grey_png(grid: ArrayLike, dtype: type[np.unsignedinteger]) -> bytes:
    array = np.asarray(grid)
    if array.dtype != dtype or array.ndim != 2:
        raise ValueError(f"expected a {np.dtype(dtype)} (H, W) grid, got {array.dtype} "
                         f"{array.shape}")
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG", optimize=False)
    return buffer.getvalue()


def png_header(data: bytes) -> tuple[int, int, int, int]:
    """``(width, height, bit_depth, colour_type)`` read from a PNG's IHDR chunk."""
    if len(data) < 33 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise ValueError("not a PNG stream")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", data[16:26])
    return width, height, bit_depth, colour_type


def decode_depth_png(data: bytes) -> NDArray[np.uint16]:
    """Decode a 16-bit greyscale PNG to its ``uint16`` count grid."""
    return _decode_grey_png(data, np.uint16, "depth")


def _decode_grey_png(data: bytes, dtype: type[np.unsignedinteger], what: str) -> NDArray[Any]:
    """A greyscale PNG of ``dtype``'s bit depth decoded (bounded), its shape checked."""
    bits = np.dtype(dtype).itemsize * 8
    width, height, bit_depth, colour_type = png_header(data)
    if bit_depth != bits or colour_type != 0:
        raise ValueError(f"{what} PNG must be {bits}-bit greyscale, got bit depth {bit_depth}, "
                         f"colour type {colour_type}")
    image = _open_bounded(data)
    image.load()
    array = np.asarray(image).astype(dtype, copy=False)
    if array.shape != (height, width):
        raise ValueError(f"decoded {what} has shape {array.shape}, header says "
                         f"{height}x{width}")
    return array


def sigma_to_counts(relative_sigma: ArrayLike) -> NDArray[np.uint8]:
    """Quantise relative depth sigmas to ``uint8`` counts of :data:`SIGMA_UNIT`: values above
    the range saturate at 255 (a lower bound), unknown (NaN, negative) cells become 0."""
    sigma = np.asarray(relative_sigma, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        counts = np.clip(np.rint(sigma / SIGMA_UNIT), 1, 255)
    return np.where(np.isfinite(sigma) & (sigma >= 0), counts, 0).astype(np.uint8)


def counts_to_sigma(counts: ArrayLike) -> NDArray[np.float32]:
    """Relative depth sigmas (float32) from ``uint8`` counts; unknown cells (0) become NaN."""
    counts = np.asarray(counts)
    sigma = counts.astype(np.float32) * np.float32(SIGMA_UNIT)
    sigma[counts == 0] = np.nan
    return sigma


def encode_sigma_png(counts: ArrayLike) -> bytes:
    """8-bit greyscale PNG bytes of an ``(H, W)`` ``uint8`` depth-sigma grid."""
    return _encode_grey_png(counts, np.uint8)


def decode_sigma_png(data: bytes) -> NDArray[np.uint8]:
    """Decode an 8-bit greyscale PNG to its ``uint8`` depth-sigma grid."""
    return _decode_grey_png(data, np.uint8, "depth-sigma")
