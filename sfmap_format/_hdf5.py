"""HDF5 encoding (``.sfmap.h5``): random access, chunked columns, variable-length blobs.

Layout (spec section "HDF5 encoding")::

    /                       attrs: format="sfmap", format_version="1.1", manifest_sha256
    /manifest               scalar UTF-8 string: the manifest JSON
    /frames/<column>        one dataset per frame-table column (strings as UTF-8 vlen)
    /frames/scores/<name>   float64 (N,)
    /frames/image           vlen uint8 (N,): JPEG bytes
    /frames/depth           vlen uint8 (N,): 16-bit PNG bytes, empty when the frame has none
    /descriptors/<set>/matrix, /descriptors/<set>/params/<name>
    /extensions/<name>/<array>
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
from numpy.typing import NDArray

from ._layout import BlobKind, StorageReader, StorageWriter
from .errors import FormatError

__all__ = ["Hdf5Reader", "Hdf5Writer", "is_hdf5"]

_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_BLOB_DATASET = {"image": "frames/image", "depth": "frames/depth"}
_BLOB_BATCH = 128


def is_hdf5(path: Path) -> bool:
    with open(path, "rb") as handle:
        return handle.read(8) == _HDF5_SIGNATURE


class Hdf5Writer(StorageWriter):
    def __init__(self, path: Path, format_version: str) -> None:
        self._file = h5py.File(path, "w")
        self._file.attrs["format"] = "sfmap"
        self._file.attrs["format_version"] = format_version
        vlen = h5py.vlen_dtype(np.uint8)
        self._blobs = {kind: self._file.create_dataset(name, shape=(0,), maxshape=(None,),
                                                       dtype=vlen, chunks=(256,))
                       for kind, name in _BLOB_DATASET.items()}
        self._pending: dict[str, list[tuple[int, NDArray[np.uint8]]]] = {k: [] for k in self._blobs}
        self._matrices: dict[str, h5py.Dataset] = {}
        self._pending_rows: dict[str, list[NDArray[np.generic]]] = {}

    def write_blob(self, kind: BlobKind, index: int, frame_id: str, data: bytes) -> None:
        pending = self._pending[kind]
        pending.append((index, np.frombuffer(data, dtype=np.uint8)))
        if len(pending) >= _BLOB_BATCH:
            self._flush(kind)

    def _flush(self, kind: str) -> None:
        pending = self._pending[kind]
        if not pending:
            return
        dataset = self._blobs[kind]
        start, stop = pending[0][0], pending[-1][0] + 1
        if stop - start != len(pending):
            raise RuntimeError("blobs must be written in frame order")
        dataset.resize((stop,))
        values = np.empty(len(pending), dtype=object)
        for k, (_, blob) in enumerate(pending):
            values[k] = blob
        # Low-level write: the high-level API mistakes equal-length blobs for a 2-D array.
        memory_space = h5py.h5s.create_simple((len(values),))
        file_space = dataset.id.get_space()
        file_space.select_hyperslab((start,), (len(values),))
        dataset.id.write(memory_space, file_space, values)
        pending.clear()

    def start_matrix(self, path: str, dtype: np.dtype, dim: int) -> None:
        self._matrices[path] = self._file.create_dataset(
            path, shape=(0, dim), maxshape=(None, dim), dtype=dtype, chunks=(1024, dim))

    def append_rows(self, path: str, rows: NDArray[np.generic]) -> None:
        pending = self._pending_rows.setdefault(path, [])
        pending.append(rows)
        if sum(len(r) for r in pending) >= 1024:
            self._flush_rows(path)

    def _flush_rows(self, path: str) -> None:
        pending = self._pending_rows.pop(path, [])
        if not pending:
            return
        rows = np.concatenate(pending, axis=0)
        dataset = self._matrices[path]
        start = dataset.shape[0]
        dataset.resize((start + rows.shape[0], dataset.shape[1]))
        dataset[start:] = rows

    def write_array(self, path: str, array: NDArray[np.generic]) -> None:
        if array.dtype.kind == "U":
            self._file.create_dataset(path, data=array.astype(object),
                                      dtype=h5py.string_dtype("utf-8"))
        elif array.size > 0 and array.ndim > 0:
            self._file.create_dataset(path, data=array, compression="gzip",
                                      compression_opts=4, shuffle=True)
        else:
            self._file.create_dataset(path, data=array)

    def write_manifest(self, manifest: bytes, digest: str) -> None:
        for path in list(self._pending_rows):
            self._flush_rows(path)
        self._file.create_dataset("manifest", data=manifest.decode("utf-8"),
                                  dtype=h5py.string_dtype("utf-8"))
        self._file.attrs["manifest_sha256"] = digest

    def close(self) -> None:
        for kind in self._blobs:
            self._flush(kind)
        self._file.flush()
        self._file.close()

    def abort(self) -> None:
        try:
            self._file.close()
        except Exception:  # noqa: BLE001 - the file is being discarded anyway
            pass


class Hdf5Reader(StorageReader):
    encoding = "hdf5"

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self._file = h5py.File(path, "r")
        except OSError as exc:
            raise FormatError(f"cannot open as HDF5: {exc}", requirement="CORE-1",
                              path=str(path)) from None
        self._blob_datasets: dict[str, h5py.Dataset] = {}
        if self._file.attrs.get("format") != "sfmap":
            self._file.close()
            raise FormatError("HDF5 file has no root attribute format='sfmap'",
                              requirement="CORE-1", path=str(path))

    def manifest_bytes(self) -> bytes:
        if "manifest" not in self._file:
            raise FormatError("no /manifest dataset", requirement="CORE-2", path=str(self.path))
        value = self._file["manifest"][()]
        return value if isinstance(value, bytes) else str(value).encode("utf-8")

    def manifest_digest(self) -> str | None:
        value = self._file.attrs.get("manifest_sha256")
        return None if value is None else str(value)

    def array_paths(self) -> Iterator[str]:
        found: list[str] = []

        def visit(name: str, obj: object) -> None:
            if isinstance(obj, h5py.Dataset) and name not in ("manifest", "frames/image",
                                                              "frames/depth"):
                found.append(name)

        self._file.visititems(visit)
        return iter(found)

    def _dataset(self, path: str) -> h5py.Dataset:
        node = self._file.get(path)
        if not isinstance(node, h5py.Dataset):
            raise FormatError("dataset is missing", requirement="CORE-3", location=path,
                              path=str(self.path))
        return node

    def read_array(self, path: str) -> NDArray[np.generic]:
        dataset = self._dataset(path)
        if h5py.check_string_dtype(dataset.dtype) is not None:
            values = dataset.asstr()[()]
            return np.asarray(list(values) if dataset.ndim else values, dtype=str)
        return np.asarray(dataset[()])

    def lazy_array(self, path: str) -> NDArray[np.generic]:
        return self._dataset(path)  # type: ignore[return-value]

    def read_blob(self, kind: BlobKind, index: int, frame_id: str) -> bytes:
        dataset = self._blob_datasets.get(kind)
        if dataset is None:  # looked up once: h5py path lookups cost more than the read
            dataset = self._blob_datasets[kind] = self._dataset(_BLOB_DATASET[kind])
        if index >= dataset.shape[0]:
            raise FormatError("blob is missing", requirement="CORE-3",
                              location=f"frames[{frame_id}].{kind}", path=str(self.path))
        return bytes(dataset[index].tobytes())

    def close(self) -> None:
        self._file.close()
