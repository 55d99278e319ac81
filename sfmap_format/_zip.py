"""Zip encoding (``.sfmap.zip``): readable from any language with zip, JSON and ``.npy``.

Layout (spec section "Zip encoding")::

    mimetype                        first member, stored: application/vnd.sfmap+zip
    images/<frame_id>.jpg           stored image bytes (JPEG, WebP or AVIF: ".jpg" regardless)
    depth/<frame_id>.png            stored 16-bit PNG bytes (absent when the frame has none)
    depth_sigma/<frame_id>.png      stored 8-bit PNG bytes (absent when the frame has none)
    frames/<column>.npy             frame-table columns (strings as little-endian UTF-32 'U')
    frames/scores/<name>.npy
    descriptors/<set>/matrix.npy    stored, so readers can memory-map it
    descriptors/<set>/params/<name>.npy
    extensions/<name>/<array>.npy
    manifest.json                   the manifest
    manifest.sha256                 hex SHA-256 of manifest.json

Readers treat the archive as untrusted data: member names are checked against path
traversal, declared sizes and compression ratios are bounded before anything is read, and
``.npy`` members are loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import io
import math
import os
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from numpy.typing import NDArray

from ._layout import MIMETYPE, BlobKind, StorageReader, StorageWriter
from .errors import FormatError, NotAnSfmapFileError, UnsafeContainerError

__all__ = ["ReadLimits", "ZipReader", "ZipWriter", "check_member_name", "is_zip"]

_BLOB_MEMBER = {"image": ("images", ".jpg"), "depth": ("depth", ".png"),
                "depth_sigma": ("depth_sigma", ".png")}
#: Blobs a frame may lack: no member then.
_OPTIONAL_BLOBS = frozenset({"depth", "depth_sigma"})


@dataclass(frozen=True)
class ReadLimits:
    """Safety limits applied before reading any zip member."""

    max_member_bytes: int = 8 << 30
    max_manifest_bytes: int = 64 << 20
    max_compression_ratio: float = 200.0
    #: The ratio limit applies to members that expand beyond this; smaller ones are harmless
    #: (repetitive string columns legitimately compress several hundred times).
    ratio_check_min_bytes: int = 64 << 20
    #: Budget for all compressed members together, expanded: many members each under the
    #: per-member limits must not add up to a bomb.
    max_inflated_total_bytes: int = 4 << 30


def is_zip(path: Path) -> bool:
    with open(path, "rb") as handle:
        return handle.read(4) == b"PK\x03\x04"


def check_member_name(name: str) -> str | None:
    """Why a member name is unsafe to use as a path, or None when it is safe (spec ZIP-2)."""
    if not name or "\\" in name or "\x00" in name:
        return "contains a backslash, NUL or is empty"
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        return "is an absolute path"
    if any(part in ("..", ".", "") for part in name.split("/")):
        return "contains a '..', '.' or empty component"
    return None


class ZipWriter(StorageWriter):
    def __init__(self, path: Path, format_version: str) -> None:
        self.path = path
        self._zip = zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True)
        self._zip.writestr(zipfile.ZipInfo("mimetype", date_time=(1980, 1, 1, 0, 0, 0)),
                           MIMETYPE.encode("ascii"), compress_type=zipfile.ZIP_STORED)
        self._spill: dict[str, tuple[tempfile._TemporaryFileWrapper[bytes], np.dtype, int,
                                     int]] = {}

    def _info(self, name: str) -> zipfile.ZipInfo:
        return zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))

    def write_blob(self, kind: BlobKind, index: int, frame_id: str, data: bytes) -> None:
        if kind in _OPTIONAL_BLOBS and not data:
            return
        folder, suffix = _BLOB_MEMBER[kind]
        self._zip.writestr(self._info(f"{folder}/{frame_id}{suffix}"), data,
                           compress_type=zipfile.ZIP_STORED)

    def start_matrix(self, path: str, dtype: np.dtype, dim: int) -> None:
        spill = tempfile.NamedTemporaryFile(dir=self.path.parent, prefix=".sfmap-rows-",
                                            delete=False)
        self._spill[path] = (spill, np.dtype(dtype), dim, 0)

    def append_rows(self, path: str, rows: NDArray[np.generic]) -> None:
        spill, dtype, dim, count = self._spill[path]
        spill.write(np.ascontiguousarray(rows, dtype=dtype.newbyteorder("<")).tobytes())
        self._spill[path] = (spill, dtype, dim, count + rows.shape[0])

    def write_array(self, path: str, array: NDArray[np.generic]) -> None:
        buffer = io.BytesIO()
        np.save(buffer, array, allow_pickle=False)
        # the spatial index is stored so that readers memory-map it and read only its blocks
        self._zip.writestr(self._info(f"{path}.npy"), buffer.getvalue(),
                           compress_type=zipfile.ZIP_STORED if path.startswith("index/")
                           else zipfile.ZIP_DEFLATED)

    def _write_spilled(self, path: str) -> None:
        spill, dtype, dim, count = self._spill.pop(path)
        spill.flush()
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(
            header, {"descr": dtype.newbyteorder("<").str, "fortran_order": False,
                     "shape": (count, dim)})
        with self._zip.open(self._info(f"{path}.npy"), "w", force_zip64=True) as out:
            out.write(header.getvalue())
            spill.seek(0)
            while chunk := spill.read(1 << 22):
                out.write(chunk)
        spill.close()
        os.unlink(spill.name)

    def write_manifest(self, manifest: bytes, digest: str) -> None:
        for path in list(self._spill):
            self._write_spilled(path)
        self._zip.writestr(self._info("manifest.json"), manifest,
                           compress_type=zipfile.ZIP_DEFLATED)
        self._zip.writestr(self._info("manifest.sha256"), digest.encode("ascii"))

    def close(self) -> None:
        self._zip.close()

    def abort(self) -> None:
        for spill, *_ in self._spill.values():
            spill.close()
            Path(spill.name).unlink(missing_ok=True)
        self._spill.clear()
        try:
            self._zip.close()
        except Exception:  # noqa: BLE001 - the file is being discarded anyway
            pass


class ZipReader(StorageReader):
    encoding = "zip"

    def __init__(self, path: Path, limits: ReadLimits | None = None) -> None:
        self.path = path
        self.limits = limits or ReadLimits()
        try:
            self._zip = zipfile.ZipFile(path, "r")
        except (zipfile.BadZipFile, OSError, ValueError, NotImplementedError) as exc:
            raise NotAnSfmapFileError(f"cannot open as zip: {exc}", requirement="CORE-1",
                                      path=str(path)) from None
        try:
            self._check_members()
        except FormatError:
            self._zip.close()
            raise
        self._names = {info.filename: info for info in self._zip.infolist()}
        self._inflated: dict[str, NDArray[np.generic]] = {}

    def _check_members(self) -> None:
        infos = self._zip.infolist()
        if not infos or infos[0].filename != "mimetype":
            raise FormatError("first member must be 'mimetype'", requirement="ZIP-1",
                              path=str(self.path))
        if infos[0].compress_type != zipfile.ZIP_STORED:
            raise FormatError("'mimetype' must be stored uncompressed", requirement="ZIP-1",
                              path=str(self.path))
        for info in infos:
            reason = check_member_name(info.filename)
            if reason:
                raise UnsafeContainerError(f"member name {info.filename!r} {reason}",
                                           requirement="ZIP-2", path=str(self.path))
            if info.file_size > self.limits.max_member_bytes:
                raise UnsafeContainerError(
                    f"member {info.filename!r} declares {info.file_size} bytes, above the "
                    f"limit of {self.limits.max_member_bytes}", requirement="ZIP-3",
                    path=str(self.path))
            ratio = info.file_size / max(info.compress_size, 1)
            if (info.compress_type != zipfile.ZIP_STORED
                    and info.file_size > self.limits.ratio_check_min_bytes
                    and ratio > self.limits.max_compression_ratio):
                raise UnsafeContainerError(
                    f"member {info.filename!r} expands {ratio:.0f}x, above the limit of "
                    f"{self.limits.max_compression_ratio:.0f}x (decompression bomb)",
                    requirement="ZIP-3", path=str(self.path))
        packed = [i for i in infos if i.compress_type != zipfile.ZIP_STORED]
        inflated = sum(i.file_size for i in packed)
        ratio = inflated / max(sum(i.compress_size for i in packed), 1)
        if inflated > self.limits.max_inflated_total_bytes or (
                inflated > self.limits.ratio_check_min_bytes
                and ratio > self.limits.max_compression_ratio):
            raise UnsafeContainerError(
                f"compressed members expand to {inflated} bytes in all ({ratio:.0f}x), above "
                f"the budget of {self.limits.max_inflated_total_bytes} bytes or "
                f"{self.limits.max_compression_ratio:.0f}x (decompression bomb)",
                requirement="ZIP-3", path=str(self.path))
        mimetype = self._read_member("mimetype", 256)
        if mimetype != MIMETYPE.encode("ascii"):
            raise FormatError(f"mimetype is {mimetype[:64]!r}, expected {MIMETYPE}",
                              requirement="ZIP-1", path=str(self.path))

    def _read_member(self, name: str, limit: int | None = None) -> bytes:
        info = self._zip.getinfo(name)
        limit = self.limits.max_member_bytes if limit is None else limit
        if info.file_size > limit:
            raise UnsafeContainerError(f"member {name!r} is larger than {limit} bytes",
                                       requirement="ZIP-3", location=name, path=str(self.path))
        try:
            with self._zip.open(info) as handle:
                data = handle.read(limit + 1)
        except (zipfile.BadZipFile, OSError, EOFError, zlib.error, NotImplementedError,
                RuntimeError, ValueError) as exc:  # bad deflate, method, encryption flag
            raise FormatError(f"member {name!r} is corrupt: {exc}", requirement="CORE-1",
                              location=name, path=str(self.path)) from None
        if len(data) > limit:
            raise UnsafeContainerError(f"member {name!r} is larger than {limit} bytes",
                                       requirement="ZIP-3", location=name, path=str(self.path))
        return data

    def _require(self, name: str, location: str) -> zipfile.ZipInfo:
        info = self._names.get(name)
        if info is None:
            raise FormatError(f"member {name!r} is missing", requirement="ZIP-4",
                              location=location, path=str(self.path))
        return info

    def manifest_bytes(self) -> bytes:
        self._require("manifest.json", "manifest")
        return self._read_member("manifest.json", self.limits.max_manifest_bytes)

    def manifest_digest(self) -> str | None:
        if "manifest.sha256" not in self._names:
            return None
        return self._read_member("manifest.sha256", 128).decode("ascii", "replace").strip()

    def array_paths(self) -> Iterator[str]:
        return (name[:-4] for name in self._names if name.endswith(".npy"))

    def read_array(self, path: str) -> NDArray[Any]:
        self._require(f"{path}.npy", path)
        data = self._read_member(f"{path}.npy")
        buffer = io.BytesIO(data)
        shape, fortran, dtype = self._npy_header(buffer, path)
        count = math.prod(shape)
        if count * dtype.itemsize != len(data) - buffer.tell():
            raise FormatError(f"array header declares {count * dtype.itemsize} bytes of data, "
                              f"the member holds {len(data) - buffer.tell()}",
                              requirement="CORE-3", location=path, path=str(self.path))
        array = np.frombuffer(bytearray(data), dtype=dtype, count=count, offset=buffer.tell())
        return array.reshape(shape, order="F" if fortran else "C")

    def _npy_header(self, handle: BinaryIO, path: str) -> tuple[tuple[int, ...], bool, np.dtype]:
        """Shape, order and dtype of a ``.npy`` header, checked before any data is read: no
        object dtype, sizes that fit; every malformed header is a FormatError."""
        try:
            version = np.lib.format.read_magic(handle)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(handle)
        except Exception as exc:  # noqa: BLE001 - numpy raises many kinds on bad headers
            raise FormatError(f"not a plain .npy array: {type(exc).__name__}: {exc}",
                              requirement="CORE-3", location=path, path=str(self.path)) from None
        if dtype.hasobject or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise FormatError("arrays must have a plain dtype and a non-negative shape",
                              requirement="CORE-3", location=path, path=str(self.path))
        if math.prod(shape) * dtype.itemsize > self.limits.max_member_bytes:
            raise UnsafeContainerError(f"array declares {shape} {dtype}, above the member "
                                       "limit", requirement="ZIP-3", location=path,
                                       path=str(self.path))
        return shape, fortran, dtype

    def stored_nbytes(self, path: str) -> int:
        return int(self._require(f"{path}.npy", path).compress_size)

    def lazy_array(self, path: str) -> NDArray[np.generic]:
        info = self._require(f"{path}.npy", path)
        if info.compress_type != zipfile.ZIP_STORED:  # read whole, once
            if path not in self._inflated:
                self._inflated[path] = self.read_array(path)
            return self._inflated[path]
        with open(self.path, "rb") as handle:
            handle.seek(info.header_offset)
            local = handle.read(30)
            if local[:4] != b"PK\x03\x04":
                raise FormatError("bad local header", requirement="CORE-1", location=path,
                                  path=str(self.path))
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            handle.seek(info.header_offset + 30 + name_len + extra_len)
            shape, fortran, dtype = self._npy_header(handle, path)
            offset = handle.tell()
        if dtype.hasobject:
            raise FormatError("arrays must have a plain dtype", requirement="CORE-3",
                              location=path, path=str(self.path))
        expected = math.prod(shape) * dtype.itemsize
        header_len = offset - (info.header_offset + 30 + name_len + extra_len)
        if header_len + expected > info.file_size:
            raise FormatError("array data is shorter than its header says",
                              requirement="CORE-3", location=path, path=str(self.path))
        if expected == 0:
            return np.zeros(shape, dtype=dtype)
        return np.memmap(self.path, dtype=dtype, mode="r", offset=offset, shape=shape,
                         order="F" if fortran else "C")

    def _blob_name(self, kind: BlobKind, frame_id: str) -> str:
        folder, suffix = _BLOB_MEMBER[kind]
        return f"{folder}/{frame_id}{suffix}"

    def read_blob(self, kind: BlobKind, index: int, frame_id: str) -> bytes:
        name = self._blob_name(kind, frame_id)
        if kind in _OPTIONAL_BLOBS and name not in self._names:
            return b""
        self._require(name, f"frames[{frame_id}].{kind}")
        return self._read_member(name)

    def close(self) -> None:
        self._zip.close()
