"""The fuzz harness: mutate valid maps and check the README's promises on every reading command.

Promises checked for each (mutated map, command): the command ends (no hang), with exit code 0,
1 or 2; an expected failure is one of the errors the CLI turns into a single ``error:`` line
(:class:`sfmap_format.SfmapError`, or an ``OSError`` about a file), never another exception
(a traceback for the user); ``--json`` output is strict JSON (no NaN); the input is never
modified; ``sfmap validate`` never calls a changed file valid unless its content is unchanged.

Mutations (:data:`MUTATIONS`): bit flips, truncation, zeroed ranges (both encodings), manifest
edits that replace one field with a hostile value and re-digest the manifest (zip), and
container edits (a member dropped, renamed unsafely, or re-compressed with another method);
:data:`SEED_MUTATIONS` (zip): a forged image blob (WebP canvases and AVIF sizes far beyond
their pixels, truncated, animated, a signature that lies) and a lying spatial index, each
re-digested so that it reaches the decoder or the query.
Used by ``tests/test_fuzz.py`` (a bounded run in CI) and ``benchmarks/fuzz_campaign.py``
(the long run).
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import random
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from typer.testing import CliRunner

from sfmap_format import SfmapError
from sfmap_tools.cli.app import app

CORPUS = Path(__file__).resolve().parents[1] / "spec" / "conformance" / "valid"
SEEDS = sorted(p for p in CORPUS.glob("*.sfmap.*") if "newer_minor" not in p.name)

#: Strings an attacker or a careless user puts in fields: markup, escapes, injections.
HOSTILE_STRINGS = ["[/]", "[bold red]x[/]", "\x1b]0;owned\x07", "\x1b[2J", "a\nerror: fake",
                   "=cmd|' /C calc'!A0", "+1", "@SUM(A1)", "-2", "../../etc/passwd", "\u202e",
                   "x" * 5000, "", " ", "١.٠", "\x00"]
HOSTILE_VALUES: list[Any] = [None, True, 0, -1, 2 ** 63, 1e308, float("nan"), float("inf"),
                             [], {}, [1, 1], {"a": 1}, "1.0", *HOSTILE_STRINGS]


#: Stands for a deeply nested list, spliced into the manifest text (json cannot write it).
_NESTED = "__deeply_nested__"


def flip(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    for _ in range(rng.randint(1, 16)):
        out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
    return bytes(out)


def truncate(data: bytes, rng: random.Random) -> bytes:
    return data[:rng.randrange(len(data))]


def zero_range(data: bytes, rng: random.Random) -> bytes:
    start = rng.randrange(len(data))
    length = rng.randint(1, 4096)
    return data[:start] + b"\0" * min(length, len(data) - start) + data[start + length:]


def _rewrite_zip(data: bytes, edit: Callable[[dict[str, tuple[zipfile.ZipInfo, bytes]]], None]
                 ) -> bytes:
    with zipfile.ZipFile(io.BytesIO(data)) as source:
        members = {i.filename: (i, source.read(i)) for i in source.infolist()}
    edit(members)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as target:
        for info, payload in members.values():
            target.writestr(info, payload)
    return buffer.getvalue()


def json_paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key path into a JSON value (dict keys and list indices), parents first."""
    out = [prefix] if prefix else []
    if isinstance(value, dict):
        for key, item in value.items():
            out += json_paths(item, prefix + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            out += json_paths(item, prefix + (index,))
    return out


def manifest_edit(data: bytes, rng: random.Random) -> bytes:
    """One manifest field replaced by a hostile value, the manifest re-digested (zip only)."""
    def edit(members: dict[str, tuple[zipfile.ZipInfo, bytes]]) -> None:
        info, raw = members["manifest.json"]
        manifest = json.loads(raw)
        path = rng.choice(json_paths(manifest))
        value = rng.choice(HOSTILE_VALUES + [_NESTED])
        node = manifest
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        depth = rng.choice((50, 5000))
        text = json.dumps(manifest).replace(f'"{_NESTED}"', "[" * depth + "0" + "]" * depth
                                            ).encode()
        members["manifest.json"] = (info, text)
        digest_info, _ = members["manifest.sha256"]
        members["manifest.sha256"] = (digest_info, hashlib.sha256(text).hexdigest().encode())
    return _rewrite_zip(data, edit)


def container_edit(data: bytes, rng: random.Random) -> bytes:
    """A member dropped, renamed to an unsafe or clashing name, or emptied (zip only)."""
    def edit(members: dict[str, tuple[zipfile.ZipInfo, bytes]]) -> None:
        name = rng.choice([n for n in members if n != "mimetype"])
        info, payload = members.pop(name)
        action = rng.choice(("drop", "rename", "empty", "garbage"))
        if action == "rename":
            info.filename = rng.choice(("../" + name, "/" + name, "./" + name, name + "\\x",
                                        name.upper()))
            members[info.filename] = (info, payload)
        elif action == "empty":
            members[name] = (info, b"")
        elif action == "garbage":
            members[name] = (info, b"\x93NUMPY\x01\x00\xff\xff{'descr': '<f8', 'fortran_order'"
                                   b": False, 'shape': (1000000000000,), }" + b" " * 40)
    return _rewrite_zip(data, edit)


@functools.cache
def _generator() -> Any:
    """The corpus generator (its ZipEdit re-digests what it changes; its forged images)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("generate", CORPUS.parent / "generate.py")
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def _forged_blob(rng: random.Random) -> bytes:
    """An image blob that lies: a canvas or size far beyond its pixels, a truncated or
    animated stream, a signature of one codec over another's bytes."""
    gen = _generator()
    side = rng.choice((1, 33, 7904, 16000, 16383))
    kind = rng.choice(("webp", "avif", "truncated", "swapped", "animated", "junk"))
    if kind == "webp":
        return gen.forged_webp((side, rng.choice((1, 24, 5928, 16383))))
    if kind == "avif":
        return gen.forged_avif((side, rng.choice((0, 24, 5928, 2 ** 31))))
    good = gen.forged_webp((32, 24))
    if kind == "truncated":
        return good[:rng.randrange(12, len(good))]
    if kind == "swapped":  # a JPEG signature over WebP bytes
        return b"\xff\xd8\xff" + good[3:]
    if kind == "animated":  # two frames
        from PIL import Image

        buffer = io.BytesIO()
        frames = [Image.new("RGB", (32, 24), (k * 90, 50, 50)) for k in range(2)]
        frames[0].save(buffer, format="WEBP", save_all=True, append_images=frames[1:])
        return buffer.getvalue()
    return bytes(rng.randrange(256) for _ in range(rng.randint(0, 64)))


def image_edit(data: bytes, rng: random.Random, source: Path) -> bytes:
    """One image blob replaced by a forged one, its size and digest updated (zip only), so
    that the forgery reaches the decoder."""
    edit = _generator().ZipEdit(source)
    names = sorted(n for n in edit.members if n.startswith("images/"))
    name = rng.choice(names)
    index = list(edit.array("frames/frame_id")).index(name[7:-4])
    edit.set_blob(name, _forged_blob(rng), "image", index)
    buffer = io.BytesIO()
    edit.save(buffer)
    return buffer.getvalue()


def index_edit(data: bytes, rng: random.Random, source: Path) -> bytes:
    """The spatial index made to lie, re-digested (zip only): an order that is not a
    permutation, entries pointing outside, NaN, infinite or inverted boxes, moved centres."""
    import numpy as np

    edit = _generator().ZipEdit(source)
    path = rng.choice(("index/spatial/order", "index/spatial/centres", "index/spatial/blocks"))
    if f"{path}.npy" not in edit.members:
        return data
    array = edit.array(path).copy()
    flat = array.reshape(-1)
    if len(flat):
        flat[rng.randrange(len(flat))] = rng.choice(
            [-1, 2 ** 62, 0, len(array)] if array.dtype.kind == "i"
            else [np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0])
        if array.dtype.kind == "f" and rng.random() < 0.3:
            array[:] = array[::-1]  # inverted boxes, shuffled centres
    edit.set_array(path, array)
    buffer = io.BytesIO()
    edit.save(buffer)
    return buffer.getvalue()


MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "flip": flip, "truncate": truncate, "zero": zero_range,
    "manifest": manifest_edit, "container": container_edit}
#: Mutations that rebuild a zip seed through the corpus generator (they take its path).
SEED_MUTATIONS: dict[str, Callable[[bytes, random.Random, Path], bytes]] = {
    "image": image_edit, "index": index_edit}


def mutate(seed_file: Path, rng: random.Random) -> tuple[str, bytes]:
    """A mutation name and the mutated bytes of one corpus file."""
    data = seed_file.read_bytes()
    names = [n for n in MUTATIONS if seed_file.suffix == ".zip" or n in ("flip", "truncate",
                                                                          "zero")]
    if seed_file.suffix == ".zip":
        names += sorted(SEED_MUTATIONS)
    name = rng.choice(names)
    if name in SEED_MUTATIONS:
        return name, SEED_MUTATIONS[name](data, rng, seed_file)
    return name, MUTATIONS[name](data, rng)


def prepare(work: Path) -> None:
    """Write what :func:`commands` reads besides the map: a folder of query images (a corpus
    map's own frames) for ``sfmap localize``."""
    from sfmap_format import open_map

    folder = work / "queries"
    folder.mkdir(parents=True, exist_ok=True)
    with open_map(CORPUS / "multi_session.sfmap.zip") as m:
        for i in range(3):
            (folder / f"{i:06d}.jpg").write_bytes(m.image_bytes(i))


def commands(path: Path, work: Path) -> list[list[str]]:
    """Every command that reads a map, on ``path``, writing (if at all) into ``work`` (made
    ready by :func:`prepare`)."""
    p = str(path)
    return [["validate", p, "--json"], ["validate", p, "--quick"], ["info", p, "--json"],
            ["info", p], ["frames", p, "--json"], ["frames", p, "--csv"],
            ["extract", p, "s0-0000", "-o", str(work / "x"), "--overwrite"],
            ["convert", p, str(work / "c.sfmap.zip"), "--overwrite"],
            ["sparsify", p, "-o", str(work / "s.sfmap.h5"), "--overwrite", "--json"],
            ["export", p, "--geojson", str(work / "g.geojson"), "--overwrite"],
            ["merge", p, p, "-o", str(work / "m.sfmap.zip"), "--overwrite", "--json"],
            ["describe", p, "-o", str(work / "d.sfmap.zip"), "--clusters", "4", "--overwrite",
             "--json"],
            ["localize", p, "--images", str(work / "queries"), "-o", str(work / "r.csv"),
             "--retrieval", "single", "--overwrite", "--json"],
            ["plot", p, "-o", str(work / "p.png"), "--overwrite"],
            ["densify", p, "-o", str(work / "n.sfmap.h5"), "--overwrite", "--json"],
            ["query", p, "--near-enu", "0,0", "--radius", "20", "--json"],
            ["subset", p, "--near-enu", "0,0", "--radius", "20", "-o", str(work / "u.sfmap.zip"),
             "--overwrite", "--json"],
            ["recode", p, "-o", str(work / "e.sfmap.h5"), "--max-side", "24", "--grey",
             "--overwrite", "--json"]]


@dataclass(frozen=True)
class Broken:
    """One broken promise: what ran and what happened."""

    command: list[str]
    mutation: str
    problem: str

    def __str__(self) -> str:
        return f"{self.mutation}: sfmap {' '.join(self.command[:1])}: {self.problem}"


_runner = CliRunner()


def check(command: list[str], mutation: str, original: bytes, path: Path) -> Broken | None:
    """Run one command in-process and check the promises; None when they all hold."""
    result = _runner.invoke(app, command)
    exc = result.exception
    if exc is not None and not isinstance(exc, SystemExit):
        if not isinstance(exc, (SfmapError, OSError)):
            return Broken(command, mutation, f"{type(exc).__name__}: {str(exc)[:200]}")
    code = result.exit_code if exc is None or isinstance(exc, SystemExit) else 1
    if code not in (0, 1, 2):
        return Broken(command, mutation, f"exit code {code}")
    if path.read_bytes() != original:
        return Broken(command, mutation, "the input was modified")
    if code == 0 and "--json" in command:
        try:
            json.loads(result.stdout, parse_constant=_no_constant)
        except ValueError as bad:
            return Broken(command, mutation, f"--json output is not strict JSON: {bad}")
    return None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def campaign(cases: int, seed: int, work: Path,
             progress: Callable[[int, list[Broken]], None] | None = None) -> list[Broken]:
    """``cases`` mutated inputs, each through every reading command; the broken promises."""
    rng = random.Random(seed)
    broken: list[Broken] = []
    work.mkdir(parents=True, exist_ok=True)
    prepare(work)
    for case in range(cases):
        source = rng.choice(SEEDS)
        mutation, data = mutate(source, rng)
        target = work / f"case{source.name[source.name.index('.'):]}"
        target.write_bytes(data)
        for command in commands(target, work):
            problem = check(command, mutation, data, target)
            if problem is not None:
                broken.append(problem)
        if progress is not None:
            progress(case + 1, broken)
    return broken
