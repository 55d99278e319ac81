"""Read pickles from mapping pipelines as data, never as code.

SF-Loc / DBA-Fusion write their outputs with ``pickle``, often holding torch tensors. A plain
``pickle.load`` would run whatever the file names; :func:`load_pickle` instead allows only
the classes such files need: numpy arrays, scalars and dtypes, ``OrderedDict``, and torch's
tensor and storage rebuild functions, which are replaced by shims that build numpy arrays.
Anything else is refused with :class:`ForbiddenPickleError` naming the file and the class, and
torch is never imported.

Torch tensors in a plain pickle reduce to ``_rebuild_tensor_v2(storage, offset, size,
stride, ...)``, and their storage to ``torch.storage._load_from_bytes(data)``, where ``data``
is the storage in torch's own serialization: the legacy stream (magic number, protocol, system
info, the storage's pickle with a persistent id, the list of storage keys, then for each key
an int64 element count and the raw little-endian elements) or the zip layout
(``*/data.pkl`` + ``*/data/<key>``, also what a whole ``torch.save`` file is). Both are parsed
here with the same restrictions.
"""

from __future__ import annotations

import io
import pickle
import zipfile
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from .base import SourceError

__all__ = ["ForbiddenPickleError", "load_pickle"]

#: Torch storage classes and the numpy dtype of their elements.
_STORAGE_DTYPES = {
    "DoubleStorage": np.float64, "FloatStorage": np.float32, "HalfStorage": np.float16,
    "BFloat16Storage": None, "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}
_TORCH_MAGIC = 0x1950A86A20F9469CFC6C
#: Largest storage a file may declare (elements), far above any map's needs.
_MAX_ELEMENTS = 1 << 33


class ForbiddenPickleError(SourceError):
    """The pickle names a class outside the allowed set; nothing from it was run."""


class _Storage:
    """A torch storage class marker: knows its element dtype."""

    def __init__(self, name: str) -> None:
        dtype = _STORAGE_DTYPES[name]
        if dtype is None:
            raise SourceError(f"torch {name} has no numpy dtype")
        self.name, self.dtype = name, np.dtype(dtype).newbyteorder("<")


def _rebuild_tensor(storage: np.ndarray, offset: int, size: tuple, stride: tuple,
                    *_: Any) -> np.ndarray:
    """A torch tensor as a numpy array (a copy of its view of the storage)."""
    if not isinstance(storage, np.ndarray):
        raise SourceError("tensor storage is not an array")
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if any(s < 0 for s in size + stride) or offset < 0:
        raise SourceError("tensor with negative size, stride or offset")
    if size and max((n - 1) * s for n, s in zip(size, stride)) + offset >= len(storage) \
            and all(n > 0 for n in size):
        raise SourceError("tensor view runs past its storage")
    item = storage.itemsize
    view = np.lib.stride_tricks.as_strided(storage[offset:], shape=size,
                                           strides=tuple(s * item for s in stride))
    return np.array(view, copy=True)


def _numpy_reconstruct() -> dict[tuple[str, str], Any]:
    from numpy._core import multiarray

    allowed: dict[tuple[str, str], Any] = {}
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(module, "_reconstruct")] = multiarray._reconstruct
        allowed[(module, "scalar")] = multiarray.scalar
    for module in ("numpy", "numpy.core.numeric", "numpy._core.numeric"):
        allowed[(module, "ndarray")] = np.ndarray
        allowed[(module, "dtype")] = np.dtype
    allowed[("numpy.core.numeric", "_frombuffer")] = _frombuffer
    allowed[("numpy._core.numeric", "_frombuffer")] = _frombuffer
    allowed[("collections", "OrderedDict")] = OrderedDict
    allowed[("_codecs", "encode")] = _latin1  # how protocol-2 pickles spell bytes
    return allowed


def _latin1(text: str, encoding: str = "latin1") -> bytes:
    if encoding not in ("latin1", "latin-1") or not isinstance(text, str):
        raise SourceError("pickle asks for a text encoding other than latin-1")
    return text.encode("latin1")


def _frombuffer(buffer: bytes, dtype: np.dtype, shape: tuple, order: str) -> np.ndarray:
    return np.frombuffer(buffer, dtype=dtype).reshape(shape, order=order).copy()


class _Unpickler(pickle.Unpickler):
    def __init__(self, stream: io.BufferedIOBase, origin: str,
                 storages: dict[str, np.ndarray] | None = None) -> None:
        super().__init__(stream)
        self.origin = origin
        self.storages = storages
        #: Storage key -> its torch storage type, for keys met in persistent ids.
        self.storage_types: dict[str, _Storage] = {}
        #: The torch.save zip archive storages are read from (None: legacy stream).
        self.archive: zipfile.ZipFile | None = None
        self.prefix = ""
        self.allowed = {**_numpy_reconstruct(),
                        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
                        ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
                        ("torch.storage", "_load_from_bytes"): self._load_from_bytes}

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self.allowed:
            return self.allowed[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _Storage(name)
        raise ForbiddenPickleError(
            f"{self.origin}: refuses to load {module}.{name} (only numpy arrays and torch "
            "tensors are read from pickles; nothing in the file was run)")

    def persistent_load(self, pid: Any) -> Any:
        if self.storages is None or not isinstance(pid, tuple) or not pid or pid[0] != "storage":
            raise ForbiddenPickleError(f"{self.origin}: unexpected persistent id")
        kind, key = pid[1], str(pid[2])
        if not isinstance(kind, _Storage):
            raise ForbiddenPickleError(f"{self.origin}: persistent id names no storage type")
        self.storage_types[key] = kind
        if self.archive is not None:  # zip layout: the bytes are at hand
            if key not in self.storages:
                self.storages[key] = _archive_storage(self.archive, self.prefix, key, kind,
                                                      self.origin)
            return self.storages[key]
        return _PendingStorage(self.storages, key)

    def _load_from_bytes(self, data: bytes) -> np.ndarray:
        return _torch_storage(data, self.origin)


class _PendingStorage:
    """A storage referenced before its bytes are read (legacy torch streams)."""

    def __init__(self, table: dict[str, np.ndarray], key: str) -> None:
        self.table, self.key = table, key


def _torch_storage(data: bytes, origin: str) -> np.ndarray:
    """The elements of one torch storage serialised by ``torch.save``."""
    if data[:2] == b"PK":
        return _resolve(_load_archive(data, origin))
    stream = io.BytesIO(data)

    def next_pickle(storages: dict | None = None) -> Any:
        unpickler = _Unpickler(stream, origin, storages)
        value = unpickler.load()
        return value, unpickler.storage_types

    magic, _ = next_pickle()
    if magic != _TORCH_MAGIC:
        raise SourceError(f"{origin}: a tensor storage is not in torch's format")
    next_pickle()  # protocol version
    next_pickle()  # system info
    storages: dict[str, np.ndarray] = {}
    value, types = next_pickle(storages)
    keys, _ = next_pickle()
    for key in keys:
        key = str(key)
        if key not in types:
            raise SourceError(f"{origin}: storage {key} has no type")
        count_bytes = stream.read(8)
        if len(count_bytes) != 8:
            raise SourceError(f"{origin}: truncated tensor storage")
        count = int.from_bytes(count_bytes, "little")
        dtype = types[key].dtype
        if count > _MAX_ELEMENTS or count * dtype.itemsize > len(data) - stream.tell():
            raise SourceError(f"{origin}: tensor storage {key} claims {count} elements, more "
                              "than the file holds")
        storages[key] = np.frombuffer(stream.read(count * dtype.itemsize), dtype).copy()
    return _resolve(value)


def _archive_storage(archive: zipfile.ZipFile, prefix: str, key: str, kind: _Storage,
                     origin: str) -> np.ndarray:
    member = f"{prefix}data/{key}"
    try:
        info = archive.getinfo(member)
    except KeyError:
        raise SourceError(f"{origin}: torch archive lacks {member}") from None
    if info.file_size > _MAX_ELEMENTS:
        raise SourceError(f"{origin}: tensor storage {key} is too large")
    return np.frombuffer(archive.read(member), kind.dtype).copy()


def _load_archive(data: bytes, origin: str) -> Any:
    """The object of a ``torch.save`` zip archive (``*/data.pkl`` + ``*/data/<key>``)."""
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        pkl = next((n for n in archive.namelist()
                    if n.endswith("/data.pkl") or n == "data.pkl"), None)
        if pkl is None:
            raise SourceError(f"{origin}: torch archive without data.pkl")
        unpickler = _Unpickler(io.BytesIO(archive.read(pkl)), origin, {})
        unpickler.archive, unpickler.prefix = archive, pkl[: -len("data.pkl")]
        return unpickler.load()


def _resolve(value: Any) -> np.ndarray:
    if isinstance(value, _PendingStorage):
        return value.table[value.key]
    if isinstance(value, np.ndarray):
        return value
    raise SourceError("a torch storage stream did not hold a storage")


def load_pickle(path: Path) -> Any:
    """The content of a pickle file, with torch tensors as numpy arrays (see the module)."""
    if not path.is_file():
        raise SourceError(f"{path}: file not found")
    with open(path, "rb") as stream:
        try:
            if stream.read(2) == b"PK":  # written by torch.save
                return _load_archive(path.read_bytes(), str(path))
            stream.seek(0)
            return _Unpickler(stream, str(path)).load()
        except ForbiddenPickleError:
            raise
        except SourceError as exc:
            raise SourceError(f"{path}: {exc}") from None
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError,
                KeyError, AttributeError, zipfile.BadZipFile) as exc:
            raise SourceError(f"{path}: not a readable pickle ({type(exc).__name__}: {exc})"
                              ) from None
