"""The frame-table columns of format v1 and the storage interface both encodings implement.

Logical paths are shared by the encodings: ``frames/<column>``, ``frames/scores/<name>``,
``descriptors/<set>/matrix``, ``descriptors/<set>/params/<name>``, ``extensions/<ext>/<array>``.
Blobs (JPEG images and depth PNGs) are addressed by frame index and id.
"""

from __future__ import annotations

import abc
import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ._json import canonical_json

__all__ = [
    "FRAME_COLUMNS",
    "INDEX_PAGE_ROWS",
    "MIMETYPE",
    "OPTIONAL_COLUMNS",
    "SHA256_LEN",
    "SIGMA_COLUMNS",
    "BlobKind",
    "ColumnSpec",
    "StorageReader",
    "StorageWriter",
    "array_digest",
    "file_sha256",
]

MIMETYPE = "application/vnd.sfmap+zip"
#: Entries of the spatial index read and cached together (one HDF5 chunk).
INDEX_PAGE_ROWS = 16384
SHA256_LEN = 32
BlobKind = Literal["image", "depth", "depth_sigma"]


@dataclass(frozen=True)
class ColumnSpec:
    """A frame-table column: dtype (``"str"`` for UTF-8 strings) and per-row shape."""

    name: str
    dtype: str
    row_shape: tuple[int, ...] = ()


FRAME_COLUMNS: tuple[ColumnSpec, ...] = (
    ColumnSpec("frame_id", "str"),
    ColumnSpec("session_id", "str"),
    ColumnSpec("camera_id", "str"),
    ColumnSpec("timestamp_ns", "int64"),
    ColumnSpec("time_system", "str"),
    ColumnSpec("t_world_cam", "float64", (3,)),
    ColumnSpec("q_world_cam", "float64", (4,)),
    ColumnSpec("image_quality", "int16"),
    ColumnSpec("image_nbytes", "int64"),
    ColumnSpec("image_sha256", "uint8", (SHA256_LEN,)),
    ColumnSpec("depth_camera_id", "str"),
    ColumnSpec("depth_unit_m", "float64"),
    ColumnSpec("depth_nbytes", "int64"),
    ColumnSpec("depth_sha256", "uint8", (SHA256_LEN,)),
)
OPTIONAL_COLUMNS: tuple[ColumnSpec, ...] = (ColumnSpec("pose_covariance", "float64", (6, 6)),)
#: Present exactly when the manifest says ``has_depth_sigma`` (DEPTH-5, since 1.2).
SIGMA_COLUMNS: tuple[ColumnSpec, ...] = (ColumnSpec("depth_sigma_nbytes", "int64"),
                                         ColumnSpec("depth_sigma_sha256", "uint8", (SHA256_LEN,)))


def file_sha256(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes, read in 4 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


def array_digest(array: NDArray[np.generic]) -> str:
    """SHA-256 of an array's content: little-endian C-order bytes, or canonical JSON for strings."""
    if array.dtype.kind in "UO":
        return hashlib.sha256(canonical_json([str(v) for v in array.tolist()])).hexdigest()
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return hashlib.sha256(little.tobytes()).hexdigest()


class StorageReader(abc.ABC):
    """Read side of an encoding: manifest bytes, named arrays and blobs."""

    encoding: str

    @abc.abstractmethod
    def manifest_bytes(self) -> bytes: ...

    @abc.abstractmethod
    def manifest_digest(self) -> str | None: ...

    @abc.abstractmethod
    def array_paths(self) -> Iterator[str]:
        """Every logical array path present in the container."""

    @abc.abstractmethod
    def read_array(self, path: str) -> NDArray[Any]:
        """Whole array, loaded (strings as a ``U`` array)."""

    @abc.abstractmethod
    def lazy_array(self, path: str) -> NDArray[np.generic]:
        """Array-like that reads rows on demand (HDF5 dataset or memory map) where possible."""

    def array_shape(self, path: str) -> tuple[int, ...]:
        """An array's shape, from its header where the encoding allows."""
        return tuple(self.lazy_array(path).shape)

    @abc.abstractmethod
    def stored_nbytes(self, path: str) -> int:
        """Bytes an array takes in the file as stored (compressed where it is)."""

    def read_rows(self, path: str, rows: NDArray[np.intp]) -> NDArray[np.generic]:
        """The rows ``rows`` (ascending, unique) of an array (strings as a ``U`` array)."""
        return np.asarray(self.lazy_array(path)[rows])

    @abc.abstractmethod
    def read_blob(self, kind: BlobKind, index: int, frame_id: str) -> bytes: ...

    @abc.abstractmethod
    def close(self) -> None: ...


class StorageWriter(abc.ABC):
    """Write side of an encoding. Blobs and descriptor rows stream; columns come at the end."""

    @abc.abstractmethod
    def write_blob(self, kind: BlobKind, index: int, frame_id: str, data: bytes) -> None: ...

    @abc.abstractmethod
    def start_matrix(self, path: str, dtype: np.dtype, dim: int) -> None: ...

    @abc.abstractmethod
    def append_rows(self, path: str, rows: NDArray[np.generic]) -> None: ...

    @abc.abstractmethod
    def write_array(self, path: str, array: NDArray[np.generic]) -> None: ...

    @abc.abstractmethod
    def write_manifest(self, manifest: bytes, digest: str) -> None: ...

    @abc.abstractmethod
    def close(self) -> None:
        """Flush everything; the file at the backend's path is complete afterwards."""

    @abc.abstractmethod
    def abort(self) -> None:
        """Release resources without completing the file (the caller deletes it)."""
