"""The fuzz harness for tile sets and query filters: lying manifests, hostile tile paths and
malformed filters through every command that reads a tile set (issue 25).

Promises checked (those of :mod:`tests.fuzz`): the command ends within :data:`HANG_S` seconds,
exits 0, 1 or 2 with one of the errors the CLI turns into an ``error:`` line, prints strict
JSON with ``--json``, and modifies neither the manifest nor its tiles.

Mutations (:data:`MUTATIONS`): a manifest field replaced by a hostile value; a tile path that
leaves the folder (by name or through a link), names a FIFO, a directory or nothing; frame and
owned counts that lie; grids of absurd size; many tiles; deep nesting; duplicate keys; flipped
or truncated bytes. ``filter`` cases keep the manifest and give ``query`` malformed times,
boxes, radii and regular expressions instead.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

from . import fuzz

TILES = fuzz.CORPUS.parent / "tiles"
SEEDS = [TILES / "enu_valid.sfmap-tiles.json", TILES / "valid.sfmap-tiles.json"]
#: A command running longer than this is a hang (the promise is 10 s; the corpus is tiny).
HANG_S = 10
NUMBERS: list[Any] = [5e-324, -5e-324, 1e308, -1e308, 2 ** 63, -(2 ** 63), 0, -1, 1e-9, 0.5,
                      7.5e6, 1e7 + 1]
HOSTILE = fuzz.HOSTILE_VALUES + NUMBERS


class Hang(Exception):
    """A command ran past :data:`HANG_S`."""


def _field(manifest: dict[str, Any], rng: random.Random, folder: Path) -> str:
    path = rng.choice(fuzz.json_paths(manifest))
    node = manifest
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = rng.choice(HOSTILE)
    return json.dumps(manifest)


def _tile_path(manifest: dict[str, Any], rng: random.Random, folder: Path) -> str:
    tile = rng.choice(manifest["tiles"])
    kind = rng.choice(("dotdot", "absolute", "link", "fifo", "directory", "missing", "inner"))
    outside = folder.parent / "outside.sfmap.zip"
    shutil.copy(fuzz.CORPUS / "minimal.sfmap.zip", outside)
    if kind == "link":
        (folder / "link.sfmap.zip").symlink_to(outside)
    elif kind == "fifo":
        os.mkfifo(folder / "fifo.sfmap.zip")
    elif kind == "directory":
        (folder / "dir.sfmap.zip").mkdir()
    tile["path"] = {"dotdot": "../outside.sfmap.zip", "absolute": str(outside),
                    "link": "link.sfmap.zip", "fifo": "fifo.sfmap.zip",
                    "directory": "dir.sfmap.zip", "missing": "nothing.sfmap.zip",
                    "inner": "sub/../../outside.sfmap.zip"}[kind]
    return json.dumps(manifest)


def _counts(manifest: dict[str, Any], rng: random.Random, folder: Path) -> str:
    tile = rng.choice(manifest["tiles"])
    for field in ("frame_count", "owned_count"):
        if field in tile and rng.random() < 0.7:
            tile[field] = max(0, tile[field] + rng.choice((-3, -1, 1, 5, 10 ** 6)))
    return json.dumps(manifest)


def _grid(manifest: dict[str, Any], rng: random.Random, folder: Path) -> str:
    grid = manifest["grid"]
    for field in ("size_m", "halo_m", "zoom"):
        if field in grid:
            grid[field] = rng.choice(NUMBERS)
    return json.dumps(manifest)


def _many(manifest: dict[str, Any], rng: random.Random, folder: Path) -> str:
    template = manifest["tiles"][0]
    enu = manifest["grid"]["scheme"] == "enu"
    count = rng.choice((1000, 20000))
    manifest["tiles"] += [{**template, "key": f"{k + 10}/{k}" if enu else f"18/{k}/{k}"}
                          for k in range(count)]
    return json.dumps(manifest)


def _nested(manifest: dict[str, Any], rng: random.Random, folder: Path) -> str:
    depth = rng.choice((100, 5000, 200000))
    return json.dumps(manifest).replace('"tiles": [', '"tiles": [' + "[" * depth + "]" * depth
                                        + ",", 1)


def _duplicate(manifest: dict[str, Any], rng: random.Random, folder: Path) -> str:
    manifest["tiles"].append(dict(rng.choice(manifest["tiles"])))
    return json.dumps(manifest)


def _bytes(manifest: dict[str, Any], rng: random.Random, folder: Path) -> str:
    text = bytearray(json.dumps(manifest).encode())
    if rng.random() < 0.5:
        return text[:rng.randrange(len(text))].decode("utf-8", "replace")
    for _ in range(rng.randint(1, 8)):
        text[rng.randrange(len(text))] = rng.randrange(32, 127)
    return text.decode("utf-8", "replace")


MUTATIONS: dict[str, Callable[[dict[str, Any], random.Random, Path], str]] = {
    "field": _field, "path": _tile_path, "counts": _counts, "grid": _grid, "many": _many,
    "nested": _nested, "duplicate": _duplicate, "bytes": _bytes}

#: Malformed query filters: (option, value).
FILTERS: list[tuple[str, str]] = [
    ("--since", "9999-12-31T23:59:59Z"), ("--until", "0001-01-01T00:00:00Z"),
    ("--since", "2262-04-12T00:00:00Z"), ("--until", "1677-09-21T00:00:00Z"),
    ("--since", "0001-01-01T00:00:00+14:00"), ("--since", "1" * 40), ("--until", "-" + "9" * 30),
    ("--since", "not a time"), ("--since", "2026-13-45T99:00:00Z"),
    ("--bbox", "inf,-inf,nan,1"), ("--bbox", "1,2,3"), ("--bbox", "200,95,-200,-95"),
    ("--bbox-enu", "nan,nan,nan,nan"), ("--bbox-enu", "1e308,1e308,-1e308,-1e308"),
    ("--near", "48.26,11.67"), ("--near", "95,500"), ("--near-enu", "inf,0"),
    ("--radius", "nan"), ("--radius", "-1"), ("--radius", "1e308"),
    ("--session", "(a+)+$"), ("--session", "[unclosed"), ("--score", "freshness>>1"),
    ("--score", "nope>=1"), ("--heading", "1e308"), ("--limit", "-5"), ("--top", "0")]


def prepare_case(seed: Path, rng: random.Random, work: Path) -> tuple[str, Path]:
    """A mutated copy of ``seed`` (and its tiles) in a fresh folder: mutation name, manifest."""
    folder = work / "set"
    shutil.rmtree(work, ignore_errors=True)
    folder.mkdir(parents=True)
    for tile in TILES.glob("*.sfmap.zip"):
        shutil.copy(tile, folder / tile.name)
    manifest = json.loads(seed.read_text())
    name = rng.choice(sorted(MUTATIONS))
    target = folder / seed.name
    target.write_text(MUTATIONS[name](manifest, rng, folder))
    return name, target


def commands(manifest: Path, work: Path, rng: random.Random) -> list[list[str]]:
    """Every command that reads a tile set, and one query with a malformed filter."""
    p = str(manifest)
    option, value = rng.choice(FILTERS)
    near = ["--near", "48.262,11.668", "--radius", "50"]
    return [["validate", p, "--json"], ["info", p, "--json"], ["frames", p, "--json"],
            ["query", p, *near, "--json"], ["query", p, "--near-enu", "0,0", "--radius", "20",
                                            "--json"],
            ["query", p, option, value, *([] if option in ("--near", "--near-enu", "--radius")
                                          else near), "--json"],
            ["localize", p, "--images", str(work / "queries"), "-o", str(work / "r.csv"),
             "--prior", rng.choice(("48.262,11.668,20", "48.262,11.668,1e9", "95,0,10",
                                    "48.262,11.668,inf")), "--overwrite", "--json"]]


def _alarm(signum: int, frame: object) -> None:
    raise Hang


def check(command: list[str], mutation: str, snapshot: dict[Path, bytes]
          ) -> fuzz.Broken | None:
    """:func:`tests.fuzz.check`'s promises, with a hang limit, and the tile set unchanged."""
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(HANG_S)
    try:
        problem = fuzz.check(command, mutation, b"", Path(os.devnull))
    except Hang:
        problem = fuzz.Broken(command, mutation, f"still running after {HANG_S} s")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    if problem is not None:
        return problem
    for path, data in snapshot.items():
        if path.read_bytes() != data:
            return fuzz.Broken(command, mutation, f"{path.name} was modified")
    return None


def _snapshot(folder: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in folder.iterdir() if p.is_file() and not p.is_symlink()
            and p.stat().st_size < 64 << 20}


def campaign(cases: int, seed: int, work: Path,
             progress: Callable[[int, list[fuzz.Broken]], None] | None = None
             ) -> list[fuzz.Broken]:
    """``cases`` mutated tile sets, each through every tile-set command; the broken promises."""
    rng = random.Random(seed)
    broken: list[fuzz.Broken] = []
    queries = work / "q"
    fuzz.prepare(queries)
    for case in range(cases):
        mutation, manifest = prepare_case(rng.choice(SEEDS), rng, work / "case")
        snapshot = _snapshot(manifest.parent)
        for command in commands(manifest, queries, rng):
            problem = check(command, mutation, snapshot)
            if problem is not None:
                broken.append(problem)
        if progress is not None:
            progress(case + 1, broken)
    return broken
