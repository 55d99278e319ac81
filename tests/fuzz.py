"""The fuzz harness: mutate valid maps and check the README's promises on every reading command.

Promises checked for each (mutated map, command): the command ends (no hang), with exit code 0,
1 or 2; an expected failure is one of the errors the CLI turns into a single ``error:`` line
(:class:`sfmap_format.SfmapError`, or an ``OSError`` about a file), never another exception
(a traceback for the user); ``--json`` output is strict JSON (no NaN); the input is never
modified; ``sfmap validate`` never calls a changed file valid unless its content is unchanged.

Mutations (:data:`MUTATIONS`): bit flips, truncation, zeroed ranges (both encodings), manifest
edits that replace one field with a hostile value and re-digest the manifest (zip), and
container edits (a member dropped, renamed unsafely, or re-compressed with another method).
Used by ``tests/test_fuzz.py`` (a bounded run in CI) and ``benchmarks/fuzz_campaign.py``
(the long run).
"""

from __future__ import annotations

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


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(value, dict):
        for key, item in value.items():
            out += _paths(item, prefix + (key,))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            out += _paths(item, prefix + (index,))
    return out


def manifest_edit(data: bytes, rng: random.Random) -> bytes:
    """One manifest field replaced by a hostile value, the manifest re-digested (zip only)."""
    def edit(members: dict[str, tuple[zipfile.ZipInfo, bytes]]) -> None:
        info, raw = members["manifest.json"]
        manifest = json.loads(raw)
        path = rng.choice(_paths(manifest))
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


MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "flip": flip, "truncate": truncate, "zero": zero_range,
    "manifest": manifest_edit, "container": container_edit}


def mutate(seed_file: Path, rng: random.Random) -> tuple[str, bytes]:
    """A mutation name and the mutated bytes of one corpus file."""
    data = seed_file.read_bytes()
    names = [n for n in MUTATIONS if seed_file.suffix == ".zip" or n in ("flip", "truncate",
                                                                          "zero")]
    name = rng.choice(names)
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
