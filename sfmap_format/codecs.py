"""Blob codecs: images (baseline JPEG; WebP and AVIF since 1.4), 16-bit PNG depth grids and
8-bit PNG depth sigmas.

Images (spec IMG-1, IMG-4): a blob's codec is told by its signature (:func:`image_codec`), never
by a name or a column, and a map's manifest lists the codecs its frames use. JPEG is the
baseline every reader decodes; WebP and AVIF are smaller at the same matching quality but
slower to decode (``benchmarks/codec_bench.py``).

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
    "DEFAULT_IMAGE_QUALITY",
    "DEFAULT_JPEG_QUALITY",
    "IMAGE_CODECS",
    "MAX_DEPTH_COUNT",
    "SIGMA_UNIT",
    "ImageSizeError",
    "counts_to_depth",
    "counts_to_sigma",
    "decode_depth_png",
    "decode_image",
    "decode_jpeg",
    "decode_sigma_png",
    "depth_to_counts",
    "encode_depth_png",
    "encode_image",
    "encode_jpeg",
    "encode_sigma_png",
    "image_codec",
    "image_size",
    "jpeg_size",
    "png_header",
    "sigma_to_counts",
    "undecodable_codecs",
]

DEFAULT_JPEG_QUALITY = 60
#: The quality each codec is encoded at when none is given: WebP and AVIF at about the
#: share of SIFT matches JPEG 60 keeps (interpolated from ``benchmarks/codec_bench.py`` on
#: KITTI 07 at 640 px: JPEG q60 0.73; WebP q60 0.65, q80 0.74; AVIF q50 0.62, q70 0.80).
DEFAULT_IMAGE_QUALITY: dict[str, int] = {"jpeg": DEFAULT_JPEG_QUALITY, "webp": 75, "avif": 60}
DEFAULT_DEPTH_UNIT_M = 0.01
MAX_DEPTH_COUNT = 65535
#: Relative depth sigma per count of a depth-sigma grid (DEPTH-5).
SIGMA_UNIT = 0.001
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Largest image a reader decodes (pixels); protects against decompression bombs in JPEG/PNG.
MAX_DECODED_PIXELS = 64_000_000


#: Image codecs a map may use (IMG-1, since 1.4): registry name -> Pillow format name.
IMAGE_CODECS: dict[str, str] = {"jpeg": "JPEG", "webp": "WEBP", "avif": "AVIF"}
#: Encoder settings beyond the quality: baseline JPEG; WebP and AVIF at their balanced speed.
_ENCODER_OPTIONS: dict[str, dict[str, Any]] = {
    "jpeg": {"progressive": False}, "webp": {"method": 4}, "avif": {"speed": 6}}


def image_codec(data: bytes) -> str | None:
    """The registry name of an image blob's codec from its signature, or None if unknown."""
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    if data[4:8] == b"ftyp" and len(data) >= 16:
        box_end = min(struct.unpack(">I", data[:4])[0], len(data), 64)
        brands = [data[i:i + 4] for i in range(8, box_end - 3, 4) if i != 12]
        if b"avif" in brands:
            return "avif"
    return None


def encode_image(image: ArrayLike, codec: str = "jpeg",
                 quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """``codec`` bytes of an ``(H, W)`` grey or ``(H, W, 3)`` RGB ``uint8`` image.

    WebP has no grey mode: a grey image is stored as RGB and decodes as RGB."""
    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim not in (2, 3) or (
            array.ndim == 3 and array.shape[2] != 3):
        raise ValueError(f"expected uint8 (H, W) or (H, W, 3) image, got {array.dtype} "
                         f"{array.shape}")
    if codec not in IMAGE_CODECS:
        raise ValueError(f"unknown image codec {codec!r}; known: {', '.join(IMAGE_CODECS)}")
    if not 1 <= quality <= 100:
        raise ValueError(f"{codec.upper()} quality must be in 1..100, got {quality}")
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format=IMAGE_CODECS[codec], quality=int(quality),
                                **_ENCODER_OPTIONS[codec])
    return buffer.getvalue()


def encode_jpeg(image: ArrayLike, quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """Baseline JPEG bytes of an ``(H, W)`` grey or ``(H, W, 3)`` RGB ``uint8`` image."""
    return encode_image(image, "jpeg", quality)


class ImageSizeError(ValueError):
    """An image stream is not of the size it must have (its camera's, IMG-2)."""


def _open_bounded(data: bytes, pillow_format: str) -> Image.Image:
    """``data`` opened by Pillow as ``pillow_format`` (header only), refused when larger
    than the decode limit or holding more than one image."""
    try:
        image = Image.open(io.BytesIO(data), formats=[pillow_format])
    except Image.DecompressionBombError as exc:  # over Pillow's own limit (179 Mpx)
        raise ValueError(f"image exceeds the decode limit: {exc}") from None
    width, height = image.size
    if width * height > MAX_DECODED_PIXELS:
        raise ValueError(f"image of {width}x{height} exceeds the decode limit")
    frames = getattr(image, "n_frames", 1)
    if frames != 1:
        raise ValueError(f"{pillow_format} stream holds {frames} images, not one")
    return image


def undecodable_codecs(codecs: tuple[str, ...]) -> list[str]:
    """Those of ``codecs`` this Pillow cannot decode (a build without AVIF, say), so that a
    reader can refuse a map at open rather than at its first image."""
    from PIL import features

    return [c for c in codecs if c not in IMAGE_CODECS
            or (c != "jpeg" and not features.check(c))]


def _open_image(data: bytes, codecs: tuple[str, ...]) -> Image.Image:
    """An image blob opened (header only), refused unless its signature is one of
    ``codecs``; a codec this Pillow lacks is named with the way out."""
    codec = image_codec(data)
    if codec not in codecs:
        found = f"found {codec.upper()}" if codec else "no known image signature"
        raise ValueError(f"not a {' or '.join(c.upper() for c in codecs)} stream ({found})")
    try:
        return _open_bounded(data, IMAGE_CODECS[codec])
    except Image.UnidentifiedImageError:
        if undecodable_codecs((codec,)):
            raise ValueError(f"this Pillow cannot decode {codec.upper()} (install a Pillow "
                             f"built with it, or convert the map with "
                             f"'sfmap recode MAP -o OUT --codec jpeg')") from None
        raise ValueError(f"{codec.upper()} header is unreadable") from None


def decode_image(data: bytes, codecs: tuple[str, ...] = tuple(IMAGE_CODECS),
                 size: tuple[int, int] | None = None) -> NDArray[np.uint8]:
    """Decode image bytes in one of ``codecs`` to an ``(H, W)`` or ``(H, W, 3)`` ``uint8``
    array (RGB order).

    ``size`` ``(width, height)``, when given, is what the stream must hold (a map image's
    camera, IMG-2): checked on the header, before a pixel is allocated, so a small stream that
    declares a huge canvas is refused without decoding it."""
    image = _open_image(data, codecs)
    if size is not None and tuple(image.size) != tuple(size):
        raise ImageSizeError(f"image is {image.size[0]}x{image.size[1]}, expected "
                             f"{size[0]}x{size[1]}")
    header = image.size
    image.load()
    if image.size != header:
        raise ValueError(f"image decodes to {image.size[0]}x{image.size[1]}, its header "
                         f"says {header[0]}x{header[1]}")
    if image.mode not in ("L", "RGB"):
        image = image.convert("RGB")
    return np.asarray(image)


def decode_jpeg(data: bytes) -> NDArray[np.uint8]:
    """Decode JPEG bytes to an ``(H, W)`` or ``(H, W, 3)`` ``uint8`` array (RGB order)."""
    return decode_image(data, ("jpeg",))


def image_size(data: bytes, codecs: tuple[str, ...] = tuple(IMAGE_CODECS)
               ) -> tuple[str, int, int]:
    """``(codec, width, height)`` of an image blob from its header, without decoding pixels."""
    image = _open_image(data, codecs)
    return str(image_codec(data)), *image.size


def jpeg_size(data: bytes) -> tuple[int, int]:
    """``(width, height)`` from a JPEG header without decoding the pixels."""
    _, width, height = image_size(data, ("jpeg",))
    return width, height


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
    image = _open_bounded(data, "PNG")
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
