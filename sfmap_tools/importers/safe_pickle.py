"""Read pickles from mapping pipelines as data, never as code.

SF-Loc / DBA-Fusion write their outputs with ``pickle``, often holding torch tensors. A plain
``pickle.load`` would run whatever the file names; :func:`load_pickle` instead allows only
what such files need: numpy arrays and scalars of plain numeric dtypes, ``OrderedDict``, and
torch's tensor and storage rebuild functions, which are replaced by shims that build numpy
arrays. Anything else is refused with :class:`ForbiddenPickleError` naming the file and the
class, and torch is never imported.

Allowed names are not enough: numpy's own ``_reconstruct`` / ``__setstate__`` trust their
arguments, and a forged dtype state made of allowed names can make numpy read file bytes as
object pointers. So every numpy and torch entry point is a shim that checks its arguments
first: dtypes must be plain numbers (bool, int, uint, float, complex: never objects, records or
sub-arrays), an array's bytes must match its shape exactly, a tensor's view must lie inside its
storage, and every allocation is charged to a budget of a few times the file's size
(:data:`BUDGET_FACTOR`, :data:`BUDGET_SLACK`), checked before the memory is taken. The
pure-Python unpickler is used (its memo is a dict: a 20-byte file cannot ask for a 4 GB memo
table), reads never ask for more bytes than the file holds, and a storage stream may not nest
another.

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
import math
import pickle
import zipfile
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO, ClassVar

import numpy as np

from .base import SourceError

__all__ = ["BUDGET_FACTOR", "BUDGET_SLACK", "ForbiddenPickleError", "load_pickle"]

#: A file may allocate at most BUDGET_FACTOR times its size plus BUDGET_SLACK bytes.
BUDGET_FACTOR = 4
BUDGET_SLACK = 256 << 20

#: Torch storage classes and the numpy dtype of their elements.
_STORAGE_DTYPES = {
    "DoubleStorage": np.float64, "FloatStorage": np.float32, "HalfStorage": np.float16,
    "BFloat16Storage": None, "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}
_TORCH_MAGIC = 0x1950A86A20F9469CFC6C
_MAX_DIMS = 32
_NUMERIC_KINDS = "biufc"


class ForbiddenPickleError(SourceError):
    """The pickle names a class or a value outside the allowed set; nothing from it was run."""


class _Budget:
    """Bytes the whole load may still allocate; charged before each allocation."""

    def __init__(self, file_size: int) -> None:
        self.file_size = file_size
        self.left = BUDGET_FACTOR * file_size + BUDGET_SLACK

    def charge(self, nbytes: int, what: str) -> None:
        if nbytes > self.left:
            raise SourceError(
                f"{what} would take {nbytes / 2**20:.0f} MiB, more than a pickle of "
                f"{self.file_size / 2**20:.1f} MiB can hold (the file is damaged or crafted)")
        self.left -= nbytes


class _Marker:
    """Stands for a class that may be named but never called (``numpy.ndarray``)."""

    def __init__(self, name: str) -> None:
        self.name = name


_NDARRAY = _Marker("numpy.ndarray")


class _Storage:
    """A torch storage class marker: knows its element dtype."""

    def __init__(self, name: str) -> None:
        dtype = _STORAGE_DTYPES[name]
        if dtype is None:
            raise SourceError(f"torch {name} has no numpy dtype")
        self.name, self.dtype = name, np.dtype(dtype).newbyteorder("<")


def _numeric_dtype(value: Any) -> np.dtype:
    """``value`` as a dtype of plain numbers; anything that could hold objects is refused."""
    if isinstance(value, str):
        try:
            value = np.dtype(value)
        except TypeError:
            raise ForbiddenPickleError(f"unknown dtype {value[:40]!r}") from None
    if not isinstance(value, np.dtype):
        raise ForbiddenPickleError(f"a dtype is a {type(value).__name__}")
    if value.kind not in _NUMERIC_KINDS or value.hasobject or value.fields is not None \
            or value.subdtype is not None:
        raise ForbiddenPickleError(f"refuses dtype {value.str} (only plain numbers are read)")
    return value


def _shape(value: Any, what: str) -> tuple[int, ...]:
    if not isinstance(value, (tuple, list)) or len(value) > _MAX_DIMS:
        raise ForbiddenPickleError(f"{what} is not a shape")
    if not all(type(n) is int and 0 <= n < 1 << 62 for n in value):
        raise ForbiddenPickleError(f"{what} holds a value that is not a size")
    return tuple(value)


def _exact_bytes(data: Any, shape: tuple[int, ...], dtype: np.dtype, what: str) -> bytes:
    if isinstance(data, str):  # protocol 0/1 pickles spell bytes as latin-1 text
        data = data.encode("latin1")
    if not isinstance(data, (bytes, bytearray)):
        raise ForbiddenPickleError(f"{what} data is a {type(data).__name__}, not bytes")
    if len(data) != math.prod(shape) * dtype.itemsize:
        raise SourceError(f"{what} of shape {shape} and dtype {dtype.str} needs "
                          f"{math.prod(shape) * dtype.itemsize} bytes, the file has {len(data)}")
    return bytes(data)


def _reconstruct(subtype: Any, shape: Any, typecode: Any) -> np.ndarray:
    """numpy's array placeholder, filled by a checked ``__setstate__`` (see ``_build``)."""
    if subtype is not _NDARRAY:
        raise ForbiddenPickleError("an array of a class other than numpy.ndarray")
    return np.empty(0, np.uint8)


def _scalar(dtype: Any, data: Any) -> Any:
    dtype = _numeric_dtype(dtype)
    return np.frombuffer(_exact_bytes(data, (), dtype, "a numpy scalar"), dtype)[0]


def _latin1(text: str, encoding: str = "latin1") -> bytes:
    if encoding not in ("latin1", "latin-1") or not isinstance(text, str):
        raise SourceError("pickle asks for a text encoding other than latin-1")
    return text.encode("latin1")


def _empty_bytes(*args: Any) -> bytes:
    """How protocol 0-2 pickles spell ``b""`` (``bytes()``, no argument)."""
    if args:
        raise ForbiddenPickleError("bytes() with arguments")
    return b""


def _dtype(spec: Any, align: Any = False, copy: Any = True) -> np.dtype:
    """A fresh dtype (never numpy's shared singleton: ``__setstate__`` may follow)."""
    if not isinstance(spec, str):
        raise ForbiddenPickleError("a dtype spelled other than by its type string")
    return _numeric_dtype(np.dtype(_numeric_dtype(spec), bool(align), True))


def _check_dtype_state(dtype: np.dtype, state: Any) -> None:
    """A dtype's pickled state may set its byte order and nothing else."""
    if not isinstance(state, tuple) or len(state) not in (8, 9) or state[0] not in (3, 4):
        raise ForbiddenPickleError("a dtype state of an unknown layout")
    order, subarray, names, fields, size, align, flags = state[1:8]
    byte_orders = ("|",) if dtype.itemsize == 1 else ("<", ">", "=")
    if order not in byte_orders or subarray is not None or names is not None \
            or fields is not None or size not in (-1, dtype.itemsize) \
            or align not in (-1, dtype.alignment) or flags != dtype.flags \
            or (len(state) == 9 and state[8] is not None):
        raise ForbiddenPickleError(f"a dtype state that changes more than the byte order "
                                   f"of {dtype.str}")


class _Context:
    """What one :func:`load_pickle` call shares across nested streams."""

    def __init__(self, origin: str, file_size: int) -> None:
        self.origin = origin
        self.file_size = file_size
        self.budget = _Budget(file_size)

    def frombuffer(self, buffer: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
        """numpy >= 1.20's protocol-5 array form."""
        dtype, shape = _numeric_dtype(dtype), _shape(shape, "an array shape")
        if order not in ("C", "F"):
            raise ForbiddenPickleError("an array order other than C or F")
        data = _exact_bytes(buffer, shape, dtype, "an array")
        self.budget.charge(len(data), "an array")
        return np.frombuffer(data, dtype).reshape(shape, order=order).copy(order="K")

    def check_array_state(self, array: np.ndarray, state: Any) -> None:
        """An array's ``__setstate__`` argument: exact bytes of a numeric dtype."""
        if array.size or not isinstance(state, tuple) or len(state) not in (4, 5):
            raise ForbiddenPickleError("an array state of an unknown layout")
        shape, dtype, fortran, data = state[-4:]
        shape, dtype = _shape(shape, "an array shape"), _numeric_dtype(dtype)
        if not isinstance(fortran, bool):
            raise ForbiddenPickleError("an array order flag that is not a bool")
        self.budget.charge(len(_exact_bytes(data, shape, dtype, "an array")), "an array")

    def rebuild_tensor(self, storage: Any, offset: Any, size: Any, stride: Any,
                       *_: Any) -> np.ndarray:
        """A torch tensor as a numpy array: a checked copy of its view of the storage."""
        if not isinstance(storage, np.ndarray) or storage.ndim != 1 \
                or not storage.flags.c_contiguous:
            raise ForbiddenPickleError("a tensor whose storage is not a storage")
        _numeric_dtype(storage.dtype)
        size, stride = _shape(size, "a tensor size"), _shape(stride, "a tensor stride")
        if type(offset) is not int or offset < 0 or len(size) != len(stride):
            raise ForbiddenPickleError("a tensor with a bad offset or stride")
        count = math.prod(size)
        if count:
            extent = offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1
            if extent > len(storage):
                raise SourceError(f"a tensor view needs {extent} elements, its storage has "
                                  f"{len(storage)}")
        self.budget.charge(count * storage.itemsize, "a tensor")
        if not count:
            return np.zeros(size, storage.dtype)
        view = np.lib.stride_tricks.as_strided(
            storage[offset:], shape=size, strides=tuple(s * storage.itemsize for s in stride))
        return np.array(view, copy=True)

    def storage_elements(self, data: bytes, dtype: np.dtype, what: str) -> np.ndarray:
        if len(data) % dtype.itemsize:
            raise SourceError(f"{what} is not a whole number of {dtype.str} elements")
        self.budget.charge(len(data), what)
        return np.frombuffer(data, dtype).copy()


class _BoundedReader:
    """A file whose reads never ask for more than the bytes left (no giant allocation)."""

    def __init__(self, stream: BinaryIO, size: int) -> None:
        self.stream, self.left = stream, size

    def read(self, n: int = -1) -> bytes:
        data = self.stream.read(self.left if n < 0 else min(n, self.left))
        self.left -= len(data)
        return data

    def readline(self) -> bytes:
        data = self.stream.readline(self.left)
        self.left -= len(data)
        return data


class _Unpickler(pickle._Unpickler):  # type: ignore[name-defined]
    """The pure-Python unpickler with a checked class list, BUILD and BYTEARRAY8."""

    dispatch: ClassVar[dict] = dict(pickle._Unpickler.dispatch)  # type: ignore[attr-defined]
    # Set by pickle._Unpickler.load; declared for the type checker.
    stack: list[Any]
    read: Callable[[int], bytes]
    append: Callable[[Any], None]

    def __init__(self, stream: Any, context: _Context, storages: dict | None = None,
                 nested: bool = False) -> None:
        super().__init__(stream)
        self.context = context
        self.storages = storages
        self.nested = nested
        #: Storage key -> its torch storage type, for keys met in persistent ids.
        self.storage_types: dict[str, _Storage] = {}
        #: The torch.save zip archive storages are read from (None: legacy stream).
        self.archive: zipfile.ZipFile | None = None
        self.prefix = ""
        allowed: dict[tuple[str, str], Any] = {("collections", "OrderedDict"): OrderedDict,
                                               ("_codecs", "encode"): _latin1,
                                               ("__builtin__", "bytes"): _empty_bytes,
                                               ("builtins", "bytes"): _empty_bytes}
        for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
            allowed[(module, "_reconstruct")] = _reconstruct
            allowed[(module, "scalar")] = _scalar
        for module in ("numpy", "numpy.core.numeric", "numpy._core.numeric"):
            allowed[(module, "ndarray")] = _NDARRAY
            allowed[(module, "dtype")] = _dtype
        for module in ("numpy.core.numeric", "numpy._core.numeric"):
            allowed[(module, "_frombuffer")] = context.frombuffer
        if not nested:  # a storage's own stream holds no tensors or storages
            allowed[("torch._utils", "_rebuild_tensor_v2")] = context.rebuild_tensor
            allowed[("torch._utils", "_rebuild_tensor")] = context.rebuild_tensor
            allowed[("torch.storage", "_load_from_bytes")] = self._load_from_bytes
        self.allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self.allowed:
            return self.allowed[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _Storage(name)
        raise ForbiddenPickleError(
            f"refuses to load {module}.{name} (only numpy arrays and torch tensors are read "
            "from pickles; nothing in the file was run)")

    def _build(self) -> None:
        state, target = self.stack[-1], self.stack[-2]
        if isinstance(target, np.dtype):
            _check_dtype_state(target, state)
        elif type(target) is np.ndarray:
            self.context.check_array_state(target, state)
        else:
            raise ForbiddenPickleError(f"refuses to set the state of a {type(target).__name__}")
        pickle._Unpickler.load_build(self)  # type: ignore[attr-defined]

    def _bytearray8(self) -> None:
        size = int.from_bytes(self.read(8), "little")
        if size > self.context.file_size:
            raise SourceError(f"a byte array of {size} bytes in a file of "
                              f"{self.context.file_size}")
        self.append(bytearray(self.read(size)))

    dispatch[pickle.BUILD[0]] = _build
    dispatch[pickle.BYTEARRAY8[0]] = _bytearray8

    def persistent_load(self, pid: Any) -> Any:
        if self.storages is None or not isinstance(pid, tuple) or len(pid) < 3 \
                or pid[0] != "storage":
            raise ForbiddenPickleError("unexpected persistent id")
        kind, key = pid[1], pid[2]
        if not isinstance(kind, _Storage) or not isinstance(key, (str, int)):
            raise ForbiddenPickleError("persistent id names no storage type")
        key = str(key)
        self.storage_types[key] = kind
        if self.archive is not None:  # zip layout: the bytes are at hand
            if key not in self.storages:
                self.storages[key] = _archive_storage(self.archive, self.prefix, key, kind,
                                                      self.context)
            return self.storages[key]
        return _PendingStorage(self.storages, key)

    def _load_from_bytes(self, data: Any) -> np.ndarray:
        if not isinstance(data, bytes):
            raise ForbiddenPickleError("a tensor storage that is not bytes")
        return _torch_storage(data, self.context)


class _PendingStorage:
    """A storage referenced before its bytes are read (legacy torch streams)."""

    def __init__(self, table: dict[str, np.ndarray], key: str) -> None:
        self.table, self.key = table, key


def _torch_storage(data: bytes, context: _Context) -> np.ndarray:
    """The elements of one torch storage serialised by ``torch.save``."""
    if data[:2] == b"PK":
        return _resolve(_load_archive(io.BytesIO(data), context, nested=True))
    stream = io.BytesIO(data)

    def next_pickle(storages: dict | None = None) -> tuple[Any, dict[str, _Storage]]:
        unpickler = _Unpickler(stream, context, storages, nested=True)
        return unpickler.load(), unpickler.storage_types

    magic, _ = next_pickle()
    if magic != _TORCH_MAGIC:
        raise SourceError("a tensor storage is not in torch's format")
    next_pickle()  # protocol version
    next_pickle()  # system info
    storages: dict[str, np.ndarray] = {}
    value, types = next_pickle(storages)
    keys, _ = next_pickle()
    if not isinstance(keys, list):
        raise ForbiddenPickleError("a storage key list that is not a list")
    for key in keys:
        key = str(key)
        if key not in types:
            raise SourceError(f"storage {key} has no type")
        count = int.from_bytes(stream.read(8), "little")
        dtype = types[key].dtype
        if count * dtype.itemsize > len(data) - stream.tell():
            raise SourceError(f"tensor storage {key} claims {count} elements, more than the "
                              "file holds")
        storages[key] = context.storage_elements(stream.read(count * dtype.itemsize), dtype,
                                                 f"tensor storage {key}")
    return _resolve(value)


def _archive_storage(archive: zipfile.ZipFile, prefix: str, key: str, kind: _Storage,
                     context: _Context) -> np.ndarray:
    member = f"{prefix}data/{key}"
    try:
        info = archive.getinfo(member)
    except KeyError:
        raise SourceError(f"torch archive lacks {member}") from None
    context.budget.charge(info.file_size, f"tensor storage {key}")
    return context.storage_elements(archive.read(member), kind.dtype, f"tensor storage {key}")


def _load_archive(stream: BinaryIO, context: _Context, nested: bool) -> Any:
    """The object of a ``torch.save`` zip archive (``*/data.pkl`` + ``*/data/<key>``)."""
    with zipfile.ZipFile(stream) as archive:
        pkl = next((i for i in archive.infolist()
                    if i.filename.endswith("/data.pkl") or i.filename == "data.pkl"), None)
        if pkl is None:
            raise SourceError("torch archive without data.pkl")
        context.budget.charge(pkl.file_size, "the archive's data.pkl")
        unpickler = _Unpickler(io.BytesIO(archive.read(pkl)), context, {}, nested=nested)
        unpickler.archive, unpickler.prefix = archive, pkl.filename[: -len("data.pkl")]
        return unpickler.load()


def _resolve(value: Any) -> np.ndarray:
    if isinstance(value, _PendingStorage):
        if value.key not in value.table:
            raise SourceError(f"storage {value.key} has no elements in the stream")
        return value.table[value.key]
    if isinstance(value, np.ndarray):
        return value
    raise SourceError("a torch storage stream did not hold a storage")


def load_pickle(path: Path) -> Any:
    """The content of a pickle file, with torch tensors as numpy arrays (see the module).

    Raises :class:`ForbiddenPickleError` for a class or value outside the allowed set and
    :class:`SourceError` for a damaged file; both name the file, and nothing in it ran.
    """
    if not path.is_file():
        raise SourceError(f"{path}: file not found")
    with open(path, "rb") as stream:
        context = _Context(str(path), path.stat().st_size)
        try:
            if stream.read(2) == b"PK":  # written by torch.save
                stream.seek(0)
                return _load_archive(stream, context, nested=False)
            stream.seek(0)
            return _Unpickler(_BoundedReader(stream, context.file_size), context).load()
        except ForbiddenPickleError as exc:
            raise ForbiddenPickleError(f"{path}: {exc}") from None
        except SourceError as exc:
            raise SourceError(f"{path}: {exc}") from None
        except MemoryError:
            raise SourceError(f"{path}: not enough memory to read this pickle") from None
        except Exception as exc:  # noqa: BLE001 - any parser failure means a damaged file
            raise SourceError(f"{path}: not a readable pickle ({type(exc).__name__}: "
                              f"{str(exc)[:200]})") from None
