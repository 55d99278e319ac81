"""HDF5 encoding (``.sfmap.h5``): random access, chunked columns, variable-length blobs.

Layout (spec section "HDF5 encoding")::

    /                       attrs: format="sfmap", format_version="1.4", manifest_sha256
    /manifest               scalar UTF-8 string: the manifest JSON
    /frames/<column>        one dataset per frame-table column (strings as UTF-8 vlen)
    /frames/scores/<name>   float64 (N,)
    /frames/image           vlen uint8 (N,): image bytes (JPEG, WebP or AVIF)
    /frames/depth           vlen uint8 (N,): 16-bit PNG bytes, empty when the frame has none
    /frames/depth_sigma     vlen uint8 (N,): 8-bit PNG bytes, only in maps with depth sigmas
    /descriptors/<set>/matrix, /descriptors/<set>/params/<name>
    /extensions/<name>/<array>
    /index/spatial/<array>  the spatial index (since 1.3), chunked by index pages
"""

from __future__ import annotations

import collections
import functools
import gc
import io
import os
import select
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import h5py
import numpy as np
from numpy.typing import NDArray

from ._layout import INDEX_PAGE_ROWS, BlobKind, StorageReader, StorageWriter
from .errors import FormatError, NotAnSfmapFileError, UnsafeContainerError

__all__ = ["Hdf5Reader", "Hdf5Writer", "is_hdf5"]

T = TypeVar("T")
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_BLOB_DATASET = {"image": "frames/image", "depth": "frames/depth",
                 "depth_sigma": "frames/depth_sigma"}
#: Blob datasets created only once a frame has such a blob (earlier frames get empty ones).
_OPTIONAL_BLOBS = frozenset({"depth_sigma"})
_BLOB_BATCH = 128
#: Frame-table rows per chunk of a numeric column.
_COLUMN_CHUNK_ROWS = 4096
#: Seconds the metadata probe may take (plus one per 100 MB of file) before the file is
#: declared corrupt: damaged HDF5 metadata can make libhdf5 loop, deaf to Ctrl-C.
PROBE_TIMEOUT_S = 2.0
#: Files up to this size have every dataset read by the probe (corrupt chunk indexes hang
#: libhdf5 on data reads too); larger ones have the first and last element of each read.
PROBE_FULL_READ_BYTES = 512 << 20


_NOT_SFMAP = "HDF5 file has no root attribute format='sfmap': not an sfmap map"


def _walk_metadata(path: Path) -> str:
    """Why the file is unsafe or broken as a map container, or "" (runs in the probe child).

    Touches every link, attribute and dataset (all data of files up to
    ``PROBE_FULL_READ_BYTES``, else the first and last element): soft and external links,
    external storage and virtual datasets are refused, since a map is untrusted data that
    must not make the reader open other files or devices.
    """
    size = path.stat().st_size
    full = size <= PROBE_FULL_READ_BYTES
    budget = max(64 << 20, 200 * size)  # what compressed chunks may expand to, at most
    with h5py.File(path, "r") as handle:
        if handle.attrs.get("format") != "sfmap":
            return _NOT_SFMAP
        problems: list[str] = []

        def visit(name: str, link: object) -> None:
            if problems:
                return
            if isinstance(link, (h5py.SoftLink, h5py.ExternalLink)):
                problems.append(f"{name}: {type(link).__name__} (links are not allowed)")
                return
            node = handle.get(name)
            dict(node.attrs.items())
            if isinstance(node, h5py.Dataset):
                plist = node.id.get_create_plist()
                if plist.get_external_count() > 0:
                    problems.append(f"{name}: external storage (data in another file)")
                elif plist.get_layout() == h5py.h5d.VIRTUAL:
                    problems.append(f"{name}: virtual dataset (data in other files)")
                elif node.size * node.dtype.itemsize > budget:
                    problems.append(f"{name}: declares {node.size * node.dtype.itemsize} "
                                    f"bytes in a file of {size} bytes")
                elif node.shape and node.size:
                    _touch(node, full)

        handle.visititems_links(visit)
        return problems[0] if problems else ""


def _touch(dataset: h5py.Dataset, full: bool) -> None:
    """Read a dataset's data (in slices of 4096 rows) or just its first and last rows."""
    rows = dataset.shape[0]
    if not full:
        dataset[0], dataset[rows - 1]
        return
    for start in range(0, rows, 4096):
        dataset[start:start + 4096]


#: Probe verdicts of recently probed files, keyed by their identity and stat (see probe).
_VERDICTS: collections.OrderedDict[tuple[int, ...], str] = collections.OrderedDict()
_VERDICTS_KEPT = 64


def probe(path: Path, timeout_s: float | None = None) -> None:
    """Walk the file's metadata in a forked child with a time limit; raise
    :class:`UnsafeContainerError` when it is unsafe, crashes libhdf5 or does not finish.
    Platforms without ``fork`` skip the probe.

    A process that opens the same file again (a server, a pipeline of commands) reuses the
    verdict while the file's device, inode, size, modification and change times are the same:
    any write to the file changes them, so a changed file is probed afresh. A map this
    process has written itself counts as probed (:func:`remember_written`).
    """
    if not hasattr(os, "fork"):
        return
    key = _identity(path)
    message = _VERDICTS.get(key)
    if message is None:
        message, final = _probe_in_child(path, timeout_s)
        if final:  # a timeout may be the machine's load, not the file: probed again next time
            _remember(key, message)
    if message == _NOT_SFMAP:
        raise NotAnSfmapFileError(message, requirement="CORE-1", path=str(path))
    if message != "ok":
        raise UnsafeContainerError(message, requirement="CORE-1", path=str(path))


def remember_written(path: Path) -> None:
    """Take a map this process's writer has just moved into place as probed and sound.

    Its structure is the writer's own (no links, no external storage, data it compressed
    itself), so opening it again in this process needs no probe until the file changes: the
    verdict is keyed by its stat like a probed file's."""
    _remember(_identity(path), "ok")


def _identity(path: Path) -> tuple[int, ...]:
    """What any write to the file changes: device, inode, size, modification and change time."""
    info = path.stat()
    return info.st_dev, info.st_ino, info.st_size, info.st_mtime_ns, info.st_ctime_ns


def _remember(key: tuple[int, ...], message: str) -> None:
    _VERDICTS[key] = message
    _VERDICTS.move_to_end(key)
    while len(_VERDICTS) > _VERDICTS_KEPT:
        _VERDICTS.popitem(last=False)


def _probe_in_child(path: Path, timeout_s: float | None) -> tuple[str, bool]:
    """The probe's verdict ("ok", or why the file is unsafe, corrupt or not a map), and
    whether it is final (False for a timeout)."""
    limit = timeout_s if timeout_s is not None else PROBE_TIMEOUT_S + path.stat().st_size / 5e7
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report and leave without running any parent cleanup
        # The parent's uncollected garbage must never be finalised here: a finaliser that
        # joins threads (an onnxruntime session's pool) waits forever for threads a forked
        # child does not have.
        gc.freeze()
        os.close(read_end)
        # Die on its own if the parent is gone before it can kill it, and never hold the
        # parent's terminal or pipes open.
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.alarm(int(limit) + 5)
        devnull = os.open(os.devnull, os.O_RDWR)
        for stream in (0, 1, 2):
            os.dup2(devnull, stream)
        try:
            message = _walk_metadata(path)
        except BaseException as exc:  # noqa: BLE001 - everything is reported to the parent
            message = f"unreadable: {type(exc).__name__}: {exc}"
        os.write(write_end, (message or "ok").encode("utf-8", "replace")[:4096])
        os._exit(0)
    os.close(write_end)
    try:
        ready, _, _ = select.select([read_end], [], [], limit)
        if not ready:
            os.kill(pid, signal.SIGKILL)
            return (f"reading the HDF5 metadata does not finish within {limit:.0f} s: the "
                    "file is corrupt"), False
        message = os.read(read_end, 4096).decode("utf-8", "replace")
    finally:
        os.close(read_end)
        _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status) or not message:
        return "reading the HDF5 metadata crashes libhdf5: the file is corrupt", True
    return message, True


def is_hdf5(path: Path) -> bool:
    with open(path, "rb") as handle:
        return handle.read(8) == _HDF5_SIGNATURE


#: What the guarded file keeps in memory after a failed write (libhdf5 unwinding within the
#: call that failed writes a few blocks, or one array); beyond it writes are dropped.
MAX_HELD_BYTES = 512 * 2**20


class GuardedFile(io.FileIO):
    """The temporary file libhdf5 writes through (h5py's file-object driver).

    When the disk is full (or the file size limit is reached) a write fails; libhdf5 then
    keeps trying to flush its caches on close and at exit, and crashed the process doing so.
    After the first failure this file stops writing to disk and keeps what libhdf5 writes in
    memory instead (up to :data:`MAX_HELD_BYTES`), so that reading back a block it has just
    written (a B-tree node, a heap) gives libhdf5 its own bytes, not zeros it would crash on;
    libhdf5 unwinds and closes normally, the writer reports :attr:`failure` and removes
    the file.
    """

    def __init__(self, path: Path) -> None:
        super().__init__(path, "w+")
        self.failure: OSError | None = None
        self._held: list[tuple[int, bytes]] = []  # (offset, bytes) after the failure
        self._held_bytes = 0

    def write(self, data: Any) -> int:
        view = memoryview(data).cast("B")
        position = self.tell()
        if self.failure is None:
            try:
                return super().write(view)
            except OSError as exc:
                self.failure = exc
        if self._held_bytes + len(view) <= MAX_HELD_BYTES:
            self._held.append((position, bytes(view)))
            self._held_bytes += len(view)
        self.seek(position + len(view))
        return len(view)

    def readinto(self, buffer: Any) -> int:
        view = memoryview(buffer).cast("B")
        position = self.tell()
        count = super().readinto(view) or 0
        end = position + len(view)
        for offset, held in self._held:  # in the order written: later writes win
            low, high = max(offset, position), min(offset + len(held), end)
            if low < high:
                if position + count < low:
                    view[count:low - position] = bytes(low - position - count)
                view[low - position:high - position] = held[low - offset:high - offset]
                count = max(count, high - position)
        self.seek(position + count)
        return count

    def truncate(self, size: int | None = None) -> int:
        if self.failure is None:
            try:
                return super().truncate(size)
            except OSError as exc:
                self.failure = exc
        return size or 0

    def flush(self) -> None:
        if self.failure is None:
            super().flush()


def _writing(method: Callable[..., T]) -> Callable[..., T]:
    """A failed write (disk full, file too large) is one plain OSError, raised once."""
    @functools.wraps(method)
    def wrapper(self: Hdf5Writer, *args: Any, **kwargs: Any) -> T:
        try:
            result = method(self, *args, **kwargs)
        except Exception:
            self._raise_failure()
            raise
        self._raise_failure()
        return result
    return wrapper


class Hdf5Writer(StorageWriter):
    def __init__(self, path: Path, format_version: str) -> None:
        self._guard = GuardedFile(path)
        self._file = h5py.File(self._guard, "w")
        self._file.attrs["format"] = "sfmap"
        self._file.attrs["format_version"] = format_version
        self._blobs = {kind: self._blob_dataset(kind) for kind in _BLOB_DATASET
                       if kind not in _OPTIONAL_BLOBS}
        self._pending: dict[str, list[tuple[int, NDArray[np.uint8]]]] = {
            k: [] for k in _BLOB_DATASET}
        self._frames = 0
        self._matrices: dict[str, h5py.Dataset] = {}
        self._pending_rows: dict[str, list[NDArray[np.generic]]] = {}
        self._pending_count: dict[str, int] = {}

    def _blob_dataset(self, kind: str) -> h5py.Dataset:
        return self._file.create_dataset(_BLOB_DATASET[kind], shape=(0,), maxshape=(None,),
                                         dtype=h5py.vlen_dtype(np.uint8), chunks=(256,))

    @_writing
    def write_blob(self, kind: BlobKind, index: int, frame_id: str, data: bytes) -> None:
        if kind == "image":
            self._frames = max(self._frames, index + 1)
        if kind in _OPTIONAL_BLOBS:
            if not data:
                return
            if kind not in self._blobs:
                self._blobs[kind] = self._blob_dataset(kind)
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
        if kind in _OPTIONAL_BLOBS:  # frames in between have none: empty elements
            start = dataset.shape[0]
        elif stop - start != len(pending):
            raise RuntimeError("blobs must be written in frame order")
        dataset.resize((stop,))
        values = np.empty(stop - start, dtype=object)
        values[:] = [np.zeros(0, np.uint8)] * (stop - start)
        for index, blob in pending:
            values[index - start] = blob
        # Low-level write: the high-level API mistakes equal-length blobs for a 2-D array.
        memory_space = h5py.h5s.create_simple((len(values),))
        file_space = dataset.id.get_space()
        file_space.select_hyperslab((start,), (len(values),))
        dataset.id.write(memory_space, file_space, values)
        pending.clear()

    @_writing
    def start_matrix(self, path: str, dtype: np.dtype, dim: int) -> None:
        self._matrices[path] = self._file.create_dataset(
            path, shape=(0, dim), maxshape=(None, dim), dtype=dtype, chunks=(1024, dim))

    @_writing
    def append_rows(self, path: str, rows: NDArray[np.generic]) -> None:
        pending = self._pending_rows.setdefault(path, [])
        pending.append(rows)
        self._pending_count[path] = self._pending_count.get(path, 0) + len(rows)
        if self._pending_count[path] >= 1024:
            self._flush_rows(path)

    def _flush_rows(self, path: str) -> None:
        pending = self._pending_rows.pop(path, [])
        self._pending_count.pop(path, None)
        if not pending:
            return
        rows = np.concatenate(pending, axis=0)
        dataset = self._matrices[path]
        start = dataset.shape[0]
        dataset.resize((start + rows.shape[0], dataset.shape[1]))
        dataset[start:] = rows

    @_writing
    def write_array(self, path: str, array: NDArray[np.generic]) -> None:
        if array.dtype.kind == "U":
            self._file.create_dataset(path, data=array.astype(object),
                                      dtype=h5py.string_dtype("utf-8"))
        elif array.size > 0 and array.ndim > 0:
            # whole rows per chunk, so that reading a few frames (a lazy query) decompresses
            # a few chunks; index pages (spatial.py) are one chunk each
            rows = (INDEX_PAGE_ROWS if path.startswith("index/")
                    else _COLUMN_CHUNK_ROWS if path.startswith("frames/") else None)
            chunks = (min(len(array), rows),) + array.shape[1:] if rows else True
            self._file.create_dataset(path, data=array, compression="gzip", chunks=chunks,
                                      compression_opts=4, shuffle=True)
        else:
            self._file.create_dataset(path, data=array)

    @_writing
    def write_manifest(self, manifest: bytes, digest: str) -> None:
        for path in list(self._pending_rows):
            self._flush_rows(path)
        self._file.create_dataset("manifest", data=manifest.decode("utf-8"),
                                  dtype=h5py.string_dtype("utf-8"))
        self._file.attrs["manifest_sha256"] = digest

    @_writing
    def close(self) -> None:
        for kind in self._blobs:
            self._flush(kind)
            if self._blobs[kind].shape[0] < self._frames:  # trailing frames without one
                self._blobs[kind].resize((self._frames,))
        self._file.flush()
        self._file.close()
        self._guard.close()

    def abort(self) -> None:
        try:
            self._file.close()
        except Exception:  # noqa: BLE001 - the file is being discarded anyway
            pass
        self._guard.close()

    def _raise_failure(self) -> None:
        """Raise the write failure the guard saw (if any) as one clear OSError."""
        failure = self._guard.failure
        if failure is None:
            return
        self.abort()
        raise OSError(failure.errno, failure.strerror or str(failure)) from None


def _boundary(method: Callable[..., T]) -> Callable[..., T]:
    """Library exceptions on a damaged file become the format's own error (CORE-1)."""
    @functools.wraps(method)
    def wrapper(self: Hdf5Reader, *args: Any, **kwargs: Any) -> T:
        try:
            return method(self, *args, **kwargs)
        except FormatError:
            raise
        except (RuntimeError, TypeError, KeyError, OSError, ValueError, UnicodeDecodeError,
                MemoryError) as exc:
            raise FormatError(f"damaged HDF5 content: {type(exc).__name__}: {exc}",
                              requirement="CORE-1", location=str(args[0]) if args else None,
                              path=str(self.path)) from None
    return wrapper


#: Rows closer than this are read as one slice (cheaper than one selection per row).
_ROW_GAP = 64


def _runs(rows: NDArray[np.intp]) -> list[NDArray[np.intp]]:
    """``rows`` (ascending) cut where consecutive rows are ``_ROW_GAP`` or more apart."""
    rows = np.asarray(rows, np.intp)
    if len(rows) == 0:
        return []
    return np.split(rows, np.flatnonzero(np.diff(rows) >= _ROW_GAP) + 1)


class Hdf5Reader(StorageReader):
    encoding = "hdf5"

    def __init__(self, path: Path) -> None:
        self.path = path
        probe(path)
        try:
            self._file = h5py.File(path, "r")
        except OSError as exc:
            raise FormatError(f"cannot open as HDF5: {exc}", requirement="CORE-1",
                              path=str(path)) from None
        self._blob_datasets: dict[str, h5py.Dataset] = {}
        if self._file.attrs.get("format") != "sfmap":
            self._file.close()
            raise NotAnSfmapFileError(_NOT_SFMAP, requirement="CORE-1", path=str(path))

    @_boundary
    def manifest_bytes(self) -> bytes:
        if "manifest" not in self._file:
            raise FormatError("no /manifest dataset", requirement="CORE-2", path=str(self.path))
        value = self._file["manifest"][()]
        return value if isinstance(value, bytes) else str(value).encode("utf-8")

    @_boundary
    def manifest_digest(self) -> str | None:
        value = self._file.attrs.get("manifest_sha256")
        return None if value is None else str(value)

    @_boundary
    def array_paths(self) -> Iterator[str]:
        found: list[str] = []

        def visit(name: str, obj: object) -> None:
            if isinstance(obj, h5py.Dataset) and name != "manifest" \
                    and name not in _BLOB_DATASET.values():
                found.append(name)

        self._file.visititems(visit)
        return iter(found)

    def _dataset(self, path: str) -> h5py.Dataset:
        node = self._file.get(path)
        if not isinstance(node, h5py.Dataset):
            raise FormatError("dataset is missing", requirement="CORE-3", location=path,
                              path=str(self.path))
        return node

    def _blob_dataset(self, kind: BlobKind) -> h5py.Dataset:
        """A blob dataset, checked to be what the layout says (one-dimensional, of
        variable-length bytes) before any element is read."""
        path = _BLOB_DATASET[kind]
        dataset = self._dataset(path)
        if dataset.ndim != 1 or h5py.check_vlen_dtype(dataset.dtype) != np.dtype(np.uint8):
            found = "strings" if h5py.check_string_dtype(dataset.dtype) is not None \
                else str(dataset.dtype)
            raise FormatError(f"blob dataset must be one-dimensional variable-length uint8, "
                              f"found {found} of shape {dataset.shape}",
                              requirement="CORE-3", location=path, path=str(self.path))
        return dataset

    @_boundary
    def read_array(self, path: str) -> NDArray[Any]:
        dataset = self._dataset(path)
        if h5py.check_string_dtype(dataset.dtype) is not None:
            values = dataset.asstr()[()]
            return np.asarray(list(values) if dataset.ndim else values, dtype=str)
        return np.asarray(dataset[()])

    @_boundary
    def lazy_array(self, path: str) -> NDArray[np.generic]:
        return self._dataset(path)  # type: ignore[return-value]

    @_boundary
    def array_shape(self, path: str) -> tuple[int, ...]:
        return tuple(self._dataset(path).shape)

    @_boundary
    def stored_nbytes(self, path: str) -> int:
        return int(self._dataset(path).id.get_storage_size())

    @_boundary
    def read_rows(self, path: str, rows: NDArray[np.intp]) -> NDArray[np.generic]:
        dataset = self._dataset(path)
        strings = h5py.check_string_dtype(dataset.dtype) is not None
        source = dataset.asstr() if strings else dataset
        parts = [source[int(run[0]):int(run[-1]) + 1][run - run[0]] for run in _runs(rows)]
        if not parts:
            return np.zeros((0,) + dataset.shape[1:], dtype=str if strings else dataset.dtype)
        values = np.concatenate(parts)
        return np.asarray(values.tolist(), dtype=str) if strings else values

    @_boundary
    def read_blob(self, kind: BlobKind, index: int, frame_id: str) -> bytes:
        dataset = self._blob_datasets.get(kind)
        if dataset is None:  # looked up once: h5py path lookups cost more than the read
            dataset = self._blob_datasets[kind] = self._blob_dataset(kind)
        if index >= dataset.shape[0]:
            raise FormatError("blob is missing", requirement="CORE-3",
                              location=f"frames[{frame_id}].{kind}", path=str(self.path))
        return bytes(dataset[index].tobytes())

    def close(self) -> None:
        self._file.close()
