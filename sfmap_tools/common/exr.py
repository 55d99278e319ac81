"""Reading the OpenEXR depth maps phone capture apps write (Record3D's "EXR + JPG" export).

OpenCV's wheels are built without OpenEXR and no maintained pure-Python reader installs here,
so this module decodes the subset those files use: single-part scan-line images, channels of
HALF, FLOAT or UINT samples, compressed with NONE, RLE, ZIPS or ZIP (OpenEXR file format
version 2, "Technical Introduction" and "The OpenEXR File Layout"). Tiled, deep, multi-part
files and the lossy codecs (PIZ, PXR24, B44, DWA) are refused by name. Every size is checked
against the file before it is used and decompression is bounded by the size the header
declares, so a hostile file cannot make the reader allocate more than its pixels.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["MAX_EXR_PIXELS", "ExrError", "read_exr_channel"]

#: EXR images above this many pixels are refused unread.
MAX_EXR_PIXELS = 100_000_000
_MAGIC = 20000630
#: Sample type codes to numpy little-endian types.
_SAMPLE_TYPES: dict[int, np.dtype] = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}
#: Compression codes to (name, scan lines per chunk); only those with a decoder are read.
_COMPRESSIONS = {0: ("NONE", 1), 1: ("RLE", 1), 2: ("ZIPS", 1), 3: ("ZIP", 16),
                 4: ("PIZ", 32), 5: ("PXR24", 16), 6: ("B44", 32), 7: ("B44A", 32),
                 8: ("DWAA", 32), 9: ("DWAB", 256)}


class ExrError(ValueError):
    """The file is not an EXR image this reader can decode (the message says why)."""


@dataclass(frozen=True)
class _Header:
    channels: list[tuple[str, np.dtype]]
    compression: int
    x_min: int
    y_min: int
    width: int
    height: int
    end: int  # offset of the chunk offset table


def _attributes(data: bytes, path: Path) -> tuple[dict[str, tuple[str, bytes]], int]:
    """The header's attributes by name as (type, raw value), and where the header ends."""
    if len(data) < 8 or struct.unpack_from("<i", data, 0)[0] != _MAGIC:
        raise ExrError(f"{path}: not an OpenEXR file")
    flags = struct.unpack_from("<I", data, 4)[0]
    if flags & 0x1E00:  # tiled, long names, deep data, multi-part
        raise ExrError(f"{path}: tiled, deep or multi-part EXR files are not read")
    attributes: dict[str, tuple[str, bytes]] = {}
    position = 8
    while True:
        name_end = data.find(b"\0", position)
        if name_end < 0:
            raise ExrError(f"{path}: the header ends early")
        if name_end == position:
            return attributes, position + 1
        type_end = data.find(b"\0", name_end + 1)
        if type_end < 0 or type_end + 5 > len(data):
            raise ExrError(f"{path}: the header ends early")
        size = struct.unpack_from("<i", data, type_end + 1)[0]
        start = type_end + 5
        if size < 0 or start + size > len(data):
            raise ExrError(f"{path}: attribute {data[position:name_end]!r} runs past the file")
        attributes[data[position:name_end].decode("latin-1")] = (
            data[name_end + 1:type_end].decode("latin-1"), data[start:start + size])
        position = start + size


def _header(data: bytes, path: Path) -> _Header:
    attributes, end = _attributes(data, path)
    for name in ("channels", "compression", "dataWindow"):
        if name not in attributes:
            raise ExrError(f"{path}: the header has no {name}")
    channels: list[tuple[str, np.dtype]] = []
    raw = attributes["channels"][1]
    position = 0
    while position < len(raw) and raw[position] != 0:
        name_end = raw.find(b"\0", position)
        if name_end < 0 or name_end + 17 > len(raw):
            raise ExrError(f"{path}: the channel list is cut short")
        kind, _, x_sampling, y_sampling = struct.unpack_from("<iiii", raw, name_end + 1)
        name = raw[position:name_end].decode("latin-1")
        if kind not in _SAMPLE_TYPES:
            raise ExrError(f"{path}: channel {name} has unknown sample type {kind}")
        if (x_sampling, y_sampling) != (1, 1):
            raise ExrError(f"{path}: channel {name} is subsampled (not read)")
        channels.append((name, _SAMPLE_TYPES[kind]))
        position = name_end + 17
    compression = attributes["compression"][1][0] if attributes["compression"][1] else -1
    if compression not in (0, 1, 2, 3):
        label = _COMPRESSIONS.get(compression, (str(compression), 0))[0]
        raise ExrError(f"{path}: {label} compression is not read (NONE, RLE, ZIPS, ZIP are)")
    x_min, y_min, x_max, y_max = struct.unpack("<iiii", attributes["dataWindow"][1][:16])
    width, height = x_max - x_min + 1, y_max - y_min + 1
    if width <= 0 or height <= 0 or width * height > MAX_EXR_PIXELS:
        raise ExrError(f"{path}: data window {width}x{height} is empty or too large")
    return _Header(sorted(channels), compression, x_min, y_min, width, height, end)


def _unrle(raw: bytes, expected: int, path: Path) -> bytes:
    out = bytearray()
    position = 0
    while position < len(raw) and len(out) < expected:
        count = struct.unpack_from("<b", raw, position)[0]
        position += 1
        if count < 0:
            out += raw[position:position - count]
            position -= count
        else:
            out += raw[position:position + 1] * (count + 1)
            position += 1
    if len(out) != expected:
        raise ExrError(f"{path}: an RLE chunk does not hold its scan lines")
    return bytes(out)


def _unzip(raw: bytes, expected: int, path: Path) -> bytes:
    inflater = zlib.decompressobj()
    try:
        out = inflater.decompress(raw, expected)
    except zlib.error as exc:
        raise ExrError(f"{path}: a ZIP chunk is corrupt ({exc})") from None
    if len(out) != expected or inflater.unconsumed_tail:
        raise ExrError(f"{path}: a ZIP chunk does not hold its scan lines")
    return out


def _unpredict(data: bytes) -> bytes:
    """Undo the ZIP/RLE codecs' byte predictor and their split into even and odd bytes."""
    deltas = np.frombuffer(data, np.uint8).astype(np.int64)
    deltas[1:] -= 128
    values = (np.cumsum(deltas) & 0xFF).astype(np.uint8)
    half = (len(values) + 1) // 2
    out = np.empty_like(values)
    out[0::2], out[1::2] = values[:half], values[half:]
    return out.tobytes()


def read_exr_channel(path: Path, channel: str | None = None) -> NDArray[np.float32]:
    """One channel of a scan-line EXR file as float32 (height, width): ``channel`` by name,
    else the only one (or ``R``, ``Y`` or ``Z`` when there are several)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ExrError(f"{path}: cannot read ({exc.strerror or exc})") from None
    header = _header(data, path)
    names = [name for name, _ in header.channels]
    wanted = channel or (names[0] if len(names) == 1 else
                         next((n for n in ("R", "Y", "Z") if n in names), None))
    if wanted not in names:
        raise ExrError(f"{path}: no channel {channel or 'R, Y or Z'} (it has {', '.join(names)})")
    line_bytes = sum(kind.itemsize for _, kind in header.channels) * header.width
    lines_per_chunk = _COMPRESSIONS[header.compression][1]
    chunks = -(-header.height // lines_per_chunk)
    if header.end + 8 * chunks > len(data):
        raise ExrError(f"{path}: the chunk offset table runs past the file")
    offsets = np.frombuffer(data, "<u8", chunks, header.end)
    out = np.empty((header.height, header.width), np.float32)
    for offset in offsets.tolist():
        if offset + 8 > len(data):
            raise ExrError(f"{path}: a chunk offset points past the file")
        y, size = struct.unpack_from("<ii", data, offset)
        first = y - header.y_min
        if first < 0 or first >= header.height or first % lines_per_chunk:
            raise ExrError(f"{path}: the chunk at byte {offset} is out of the data window")
        if size < 0 or offset + 8 + size > len(data):
            raise ExrError(f"{path}: the chunk at byte {offset} runs past the end of the file")
        lines = min(lines_per_chunk, header.height - first)
        expected = lines * line_bytes
        raw = data[offset + 8:offset + 8 + size]
        if header.compression == 0 or size == expected:  # stored as is when not smaller
            pixels = raw
        elif header.compression == 1:
            pixels = _unpredict(_unrle(raw, expected, path))
        else:
            pixels = _unpredict(_unzip(raw, expected, path))
        if len(pixels) != expected:
            raise ExrError(f"{path}: the chunk at byte {offset} has {len(pixels)} bytes, "
                           f"not {expected}")
        _place(out[first:first + lines], pixels, header, wanted)
    return out


def _place(target: NDArray[np.float32], pixels: bytes, header: _Header, wanted: str) -> None:
    """Copy channel ``wanted`` of a chunk's scan lines (each line: channel after channel)."""
    lines = target.shape[0]
    position = 0
    rows = np.frombuffer(pixels, np.uint8).reshape(lines, -1)
    for name, kind in header.channels:
        width_bytes = kind.itemsize * header.width
        if name == wanted:
            block = np.ascontiguousarray(rows[:, position:position + width_bytes])
            target[:] = block.view(kind).reshape(lines, header.width).astype(np.float32)
            return
        position += width_bytes
