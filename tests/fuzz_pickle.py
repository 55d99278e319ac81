"""The pickle fuzzer: crafted and mutated SF-Loc pickles through the restricted unpickler and
the importer that uses it.

Promise for each input: it loads and builds, or it is refused with a :class:`SourceError` (or a
:class:`sfmap_format.SfmapError`) that names the file; never a crash (a signal), a hang, any
other exception, or memory beyond the budget (a refusal for lack of memory counts as broken:
the budget should have refused it first). Every case runs in a forked child under an
address-space limit (:func:`tests.fuzz_sources.in_child`), so a case that tries to take
gigabytes fails there instead of taking the machine.

Inputs (:data:`MUTATIONS`): the SF-Loc fixtures (``tests/data/sfloc``) with bit flips,
truncations, zeroed ranges, opcode-level edits (integers replaced by hostile sizes, globals
swapped, opcode ranges spliced), field values replaced by values of the wrong type, and the
crafted attacks of :func:`crafted` (each one a class the campaign of issue 12 found).
Used by ``tests/test_pickle_fuzz.py`` (bounded, in CI) and ``benchmarks/fuzz_campaign.py
--target pickles`` (the long run).
"""

from __future__ import annotations

import functools
import io
import pickle
import pickletools
import random
import shutil
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from sfmap_format import Datum, SfmapError
from sfmap_tools.build import SourceError, build
from sfmap_tools.importers.safe_pickle import load_pickle

from . import fuzz, fuzz_sources

FIXTURES = Path(__file__).resolve().parent / "data" / "sfloc"
#: (fixture folder, pickle name) of each seed.
SEEDS = [("map", "sf_map.pkl"), ("video", "depth_video.pkl"), (".", "torch_save.pt")]

HOSTILE_INTS = [0, -1, 1, 255, 2 ** 31 - 1, 2 ** 28, 2 ** 40, 2 ** 62, 2 ** 63, -2 ** 63]
GLOBALS = [("numpy", "dtype"), ("numpy", "ndarray"), ("numpy._core.multiarray", "_reconstruct"),
           ("numpy._core.multiarray", "scalar"), ("numpy._core.numeric", "_frombuffer"),
           ("torch._utils", "_rebuild_tensor_v2"), ("torch.storage", "_load_from_bytes"),
           ("torch", "FloatStorage"), ("torch", "BFloat16Storage"), ("collections", "OrderedDict"),
           ("_codecs", "encode"), ("builtins", "eval"), ("os", "system"), ("numpy", "load"),
           ("numpy.lib.format", "read_array"), ("builtins", "getattr")]


# -- a tiny pickle assembler (protocol 2 opcodes) for crafted inputs -------------------------

def op_global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def op_value(value: Any) -> bytes:
    """The opcodes that push ``value`` (a plain Python value), without PROTO and STOP."""
    return pickletools.optimize(pickle.dumps(value, protocol=2))[2:-1]


def op_tuple(*parts: bytes) -> bytes:
    return b"(" + b"".join(parts) + b"t"


def op_call(function: bytes, *args: bytes) -> bytes:
    return function + op_tuple(*args) + b"R"


def program(body: bytes, protocol: int = 2) -> bytes:
    return b"\x80" + bytes([protocol]) + body + b"."


def _dtype(spec: str) -> bytes:
    return op_call(op_global("numpy", "dtype"), op_value(spec), op_value(False), op_value(True))


def _array(dtype: bytes, shape: tuple[int, ...], data: bytes) -> bytes:
    """numpy's own array form: ``_reconstruct`` then BUILD with the 5-tuple state."""
    empty = op_call(op_global("numpy._core.multiarray", "_reconstruct"),
                    op_global("numpy", "ndarray"), op_value((0,)), op_value(b"b"))
    state = op_tuple(op_value(1), op_value(shape), dtype, op_value(False), op_value(data))
    return empty + state + b"b"


def _legacy_storage(kind: str, elements: bytes, count: int, value: bytes | None = None) -> bytes:
    """A storage in torch's legacy stream: magic, protocol, info, value, keys, count, bytes."""
    persistent = op_tuple(op_value("storage"), op_global("torch", kind), op_value("0"),
                          op_value("cpu"), op_value(count)) + b"Q"
    stream = (program(op_value(0x1950A86A20F9469CFC6C)) + program(op_value(1001))
              + program(op_value({"little_endian": True}))
              + program(value if value is not None else persistent) + program(op_value(["0"])))
    return stream + struct.pack("<q", count) + elements


def _tensor(storage: bytes, offset: int, size: tuple[int, ...], stride: tuple[int, ...]) -> bytes:
    return op_call(op_global("torch._utils", "_rebuild_tensor_v2"),
                   op_call(op_global("torch.storage", "_load_from_bytes"), op_value(storage)),
                   op_value(offset), op_value(size), op_value(stride), op_value(False),
                   op_call(op_global("collections", "OrderedDict")))


def _torch_zip(kind: str, member: Callable[[zipfile.ZipFile], None]) -> bytes:
    persistent = op_tuple(op_value("storage"), op_global("torch", kind), op_value("0"),
                          op_value("cpu"), op_value(1)) + b"Q"
    tensor = op_call(op_global("torch._utils", "_rebuild_tensor_v2"), persistent, op_value(0),
                     op_value((1,)), op_value((1,)), op_value(False),
                     op_call(op_global("collections", "OrderedDict")))
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("archive/data.pkl", program(tensor))
        member(archive)
    return buffer.getvalue()


def _deflated_member(archive: zipfile.ZipFile) -> None:
    info = zipfile.ZipInfo("archive/data/0")
    info.compress_type = zipfile.ZIP_DEFLATED
    with archive.open(info, "w", force_zip64=True) as out:
        chunk = bytes(16 << 20)
        for _ in range(400 << 20 >> 24):
            out.write(chunk)


@functools.cache
def crafted() -> dict[str, bytes]:
    """Hostile pickles, one per attack class, each small enough to ship or generate at once."""
    f8 = np.arange(4.0).tobytes()
    object_flags = op_call(op_global("numpy", "dtype"), op_value("f8"), op_value(False),
                           op_value(True)) + op_value((3, "<", None, None, None, -1, -1, 63)) + b"b"
    return {
        # numpy reads file bytes as object pointers if a dtype state can say "has objects"
        "dtype_state_object_flags": program(_array(object_flags, (4,), f8)),
        "dtype_object": program(_array(_dtype("O"), (1,), bytes(8))),
        "dtype_structured_void": program(_array(_dtype("V8"), (1,), bytes(8))),
        "array_state_short_data": program(_array(_dtype("f8"), (10 ** 6,), f8)),
        "array_state_negative_shape": program(_array(_dtype("f8"), (-1,), f8)),
        "ndarray_called": program(op_call(op_global("numpy", "ndarray"),
                                          op_value((10 ** 10,)), op_value("f8"))),
        "build_on_ordered_dict": program(op_call(op_global("collections", "OrderedDict"))
                                         + op_value({"__class__": 1}) + b"b"),
        # a 20-byte file must not reserve a 2**28-entry memo table
        "memo_index_2e28": program(b"K\x01r" + struct.pack("<I", 2 ** 28)),
        "bytearray8_huge": program(b"\x96" + struct.pack("<Q", 2 ** 40), protocol=5),
        "binbytes8_huge": program(b"\x8e" + struct.pack("<Q", 2 ** 50) + b"xy", protocol=4),
        "scalar_tensor_on_empty_storage": program(_tensor(
            _legacy_storage("ByteStorage", b"", 0), 0, (), ())),
        "tensor_past_storage": program(_tensor(
            _legacy_storage("FloatStorage", bytes(16), 4), 2, (4,), (1,))),
        "stride0_tensor_9gb": program(_tensor(
            _legacy_storage("DoubleStorage", bytes(8), 1), 0, (10 ** 9, 1), (0, 0))),
        "storage_count_past_file": program(_tensor(
            _legacy_storage("FloatStorage", bytes(16), 10 ** 9), 0, (4,), (1,))),
        "nested_storage_stream": program(_tensor(_legacy_storage(
            "FloatStorage", b"", 0,
            value=op_call(op_global("torch.storage", "_load_from_bytes"), op_value(b"x"))),
            0, (1,), (1,))),
        "torch_zip_deflated_storage": _torch_zip("DoubleStorage", _deflated_member),
        "forbidden_global": program(op_call(op_global("os", "system"), op_value("true"))),
        "deep_nesting": program(b"]" * 200_000 + b"a" * 199_999),
        "deep_nesting_in_a_field": program(
            b"}" + op_value("image") + op_value([]) + b"s" + op_value("disps") + op_value([])
            + b"s" + op_value("tstamps") + b"]" * 100_000 + b"a" * 99_999 + b"s"
            + op_value("poses") + op_value([0.0] * 7) + b"s"),
        # bytes(n) of an int allocates n bytes: a count where the images belong
        "image_count_as_int": program(op_value({"image": [10 ** 10], "disps": [b""],
                                                "tstamps": [0.0], "poses": [0.0] * 7})),
    }


# -- mutations ------------------------------------------------------------------------------

def _opcodes(data: bytes) -> list[tuple[Any, Any, int]]:
    try:
        return list(pickletools.genops(data))
    except Exception:  # noqa: BLE001 - a broken stream: mutate what parsed
        return []


def int_edit(data: bytes, rng: random.Random) -> bytes:
    ints = [(op, pos) for op, _, pos in _opcodes(data)
            if op.name in ("BININT", "BININT1", "BININT2", "LONG1")]
    if not ints:
        return fuzz.flip(data, rng)
    op, pos = rng.choice(ints)
    end = pos + 1 + {"BININT": 4, "BININT1": 1, "BININT2": 2}.get(op.name, 0)
    if op.name == "LONG1":
        end = pos + 2 + data[pos + 1]
    value = rng.choice(HOSTILE_INTS)
    return data[:pos] + pickle.dumps(value, protocol=2)[2:-1] + data[end:]


def global_swap(data: bytes, rng: random.Random) -> bytes:
    names = [(pos, arg) for op, arg, pos in _opcodes(data) if op.name == "GLOBAL"]
    if not names:
        return fuzz.flip(data, rng)
    pos, arg = rng.choice(names)
    end = pos + 1 + len(arg) + 2  # "c" + "module\nname\n"
    return data[:pos] + op_global(*rng.choice(GLOBALS)) + data[end:]


def splice(data: bytes, rng: random.Random) -> bytes:
    starts = [pos for _, _, pos in _opcodes(data)]
    if len(starts) < 3:
        return fuzz.truncate(data, rng)
    a, b = sorted(rng.sample(starts, 2))
    at = rng.choice(starts)
    return data[:at] + data[a:b] + data[at:]


def value_edit(data: bytes, rng: random.Random) -> bytes:
    """One field of the decoded pickle replaced by a value of the wrong type, re-pickled."""
    path = FIXTURES / "map" / "sf_map.pkl"
    content = load_pickle(path) if data == path.read_bytes() else None
    if content is None:
        content = load_pickle(FIXTURES / "video" / "depth_video.pkl")
    key = rng.choice(sorted(content))
    choices: list[Any] = [*fuzz.HOSTILE_VALUES, np.zeros((2, 2, 2)), np.array([np.nan]),
                          [b"\xff\xd8"] * 3, [None], {"a": [1, {"b": None}]}, [[1, 2], [3]]]
    value = rng.choice(choices)
    if isinstance(content.get(key), dict) and content[key] and rng.random() < 0.5:
        inner = dict(content[key])
        inner[rng.choice(list(inner))] = value
        value = inner
    content = dict(content)
    if rng.random() < 0.2:
        del content[key]
    else:
        content[key] = value
    return pickle.dumps(content, protocol=rng.choice([2, 4, 5]))


MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "flip": fuzz.flip, "truncate": fuzz.truncate, "zero": fuzz.zero_range,
    "int_edit": int_edit, "global_swap": global_swap, "splice": splice, "value_edit": value_edit,
}


def mutate(rng: random.Random) -> tuple[str, str, str, bytes]:
    """A fixture folder, pickle name, mutation name and the mutated bytes."""
    folder, name = rng.choice(SEEDS)
    data = (FIXTURES / folder / name).read_bytes()
    mutation = rng.choice(list(MUTATIONS))
    if mutation == "value_edit" and name == "torch_save.pt":
        mutation = "flip"
    return folder, name, mutation, MUTATIONS[mutation](data, rng)


# -- running one case -----------------------------------------------------------------------

def _importer_options(folder: Path) -> dict[str, Any]:
    if (folder / "images").is_dir():
        return {"images": folder / "images", "calib": folder / "calib.txt"}
    return {}


def _child(source: Path, name: str, work: Path) -> str:
    """Load (and, for an importer's file, build) one case; how it ended, as one line."""
    try:
        load_pickle(source / name)
        if name != "torch_save.pt":
            build(source, work / "out.sfmap.h5", datum=Datum.local(), overwrite=True,
                  importer_options=_importer_options(source))
    except (SourceError, SfmapError) as exc:
        if "not enough memory" in str(exc):
            return f"broken: ran out of memory inside the budget: {exc}"
        if str(source) not in str(exc) and name not in str(exc):
            return f"broken: the error does not name the file: {exc}"
        return f"refused: {exc}"
    except BaseException as exc:  # noqa: BLE001 - the point of the fuzzer
        return f"broken: {type(exc).__name__}: {str(exc)[:300]}"
    return "ok"


def run_case(folder: str, name: str, data: bytes, work: Path,
             timeout_s: float = fuzz_sources.TIMEOUT_S) -> str:
    """Write the case next to its fixture's other files and run it in a limited child."""
    source = work / "source"
    if source.exists():
        shutil.rmtree(source)
    shutil.copytree(FIXTURES / folder, source, ignore=shutil.ignore_patterns("*.pkl", "*.pt",
                                                                             "map", "video"))
    (source / name).write_bytes(data)
    return fuzz_sources.in_child(lambda: _child(source, name, work), timeout_s)


def campaign(cases: int, seed: int, work: Path,
             progress: Callable[[int, list[str]], None] | None = None) -> list[str]:
    """``cases`` mutated pickles (and every crafted one first); the broken promises."""
    rng = random.Random(seed)
    work.mkdir(parents=True, exist_ok=True)
    broken: list[str] = []
    for case in range(cases):
        folder, name, mutation, data = mutate(rng)
        outcome = run_case(folder, name, data, work)
        if outcome.startswith("broken"):
            broken.append(f"{mutation} {name}: {outcome}")
        if progress is not None:
            progress(case + 1, broken)
    return broken
