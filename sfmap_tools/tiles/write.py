"""Tile sets on an ENU square grid: ``sfmap tile``, and what tile-set updates share.

Tiling routes every frame of the inputs to the tile owning its camera centre and, as a halo
copy, to each neighbour whose square grown by ``halo_m`` holds it (spec TILE-6..9). Each tile
is then an independent task (:mod:`sfmap_tools.common.parallel`) that writes one map file; the
manifest is written last. Updating a tile set is :mod:`sfmap_tools.tiles.update`.
"""

from __future__ import annotations

import os
import re
import resource
import time
import uuid
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Datum, ProvenanceEntry, SfMap, __version__, open_map
from sfmap_format.errors import FormatError
from sfmap_format.geodesy import enu2geodetic
from sfmap_format.tiles import EnuGrid, Tile, TileFiles, TileSet, file_sha256
from sfmap_format.writer import is_stale_temporary, now_utc, write_atomically

from ..common.errors import ToolError
from ..common.framecopy import FramePicks, write_frames
from ..common.parallel import describe_workers, run_tasks
from ..common.poses import rebased_poses
from ..common.recode import RecodeOptions
from ..curate.merge import (
    SessionCounts,
    shared_descriptor_sets,
    union_by_id,
)

__all__ = ["TileSetResult", "TilingError", "owned_rows", "tile_maps", "tileset_summary"]

NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]


class TilingError(ToolError):
    """The inputs cannot be tiled, or the tile set updated, as asked."""


@dataclass
class TileSetResult:
    """What a tiling or an update did (``--json`` of ``sfmap tile`` / tile-set merges)."""

    manifest: str
    operation: str
    tiles: int
    tiles_written: list[str]
    frames_in: int
    frames_owned: int
    frames_halo: int
    bytes_written: int
    seconds: float
    workers: str
    sessions: dict[str, SessionCounts] = field(default_factory=dict)
    #: Peak resident memory (kB) of each process that ran tile tasks.
    worker_peak_rss_kb: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["sessions"] = {k: {**asdict(v), "kept": v.kept} for k, v in self.sessions.items()}
        return out


# -- tasks: plain data, so that they travel to worker processes ---------------------------

@dataclass(frozen=True)
class TileWriteTask:
    key: str
    output: str
    sources: tuple[str, ...]
    picks: FramePicks
    owned_count: int
    datum: Datum
    entry: ProvenanceEntry
    images: RecodeOptions | None


def peak_rss_of_process() -> tuple[str, int]:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return f"{os.uname().nodename}:{os.getpid()}", peak


def write_tile(task: TileWriteTask) -> tuple[Tile, tuple[str, int]]:
    """Write one tile file; its manifest entry."""
    with ExitStack() as stack:
        # Every source is used (the task lists only the files it takes frames from).
        maps = [stack.enter_context(open_map(p, lazy=True)) for p in task.sources]
        shared = shared_descriptor_sets(maps, (), [])  # the parent reported what is dropped
        cameras = union_by_id(maps, "cameras", "camera")
        sessions = union_by_id(maps, "sessions", "session")
        used_sessions: set[str] = set()
        for k in range(len(maps)):  # the picked rows only: a city-sized input is not read whole
            rows = np.unique(task.picks.row[task.picks.source == k])
            used_sessions.update(maps[k].column("session_id", rows).astype(str).tolist())
        map_id = str(uuid.uuid4())
        write_frames(task.output, maps, task.picks, task.datum, cameras=cameras,
                     sessions=[s for s in sessions if s.session_id in used_sessions],
                     descriptor_sets=shared, entry=task.entry, images=task.images,
                     map_id=map_id)
    # The stored positions are the picks' exactly (write_frames keeps or sets them from them).
    lat, lon, _ = enu2geodetic(task.picks.T_world_cam[:, :3, 3], *task.datum.origin,
                               crs=task.datum.crs)
    tile = Tile(key=task.key, path=task.output, sha256=file_sha256(Path(task.output)),
                map_id=map_id, frame_count=len(task.picks), owned_count=task.owned_count,
                extent=(float(lat.min()), float(lon.min()), float(lat.max()), float(lon.max())))
    return tile, peak_rss_of_process()


# -- tiling -----------------------------------------------------------------------------

def tile_folder(manifest: Path) -> Path:
    name = manifest.name
    stem = name[:-len(".sfmap-tiles.json")] if name.endswith(".sfmap-tiles.json") \
        else manifest.stem
    return manifest.parent / f"{stem}.tiles"


#: The names :func:`tile_file_path` gives: ``I_J.HEX12.sfmap.h5`` (or ``.zip``).
_TILE_FILE_NAME = re.compile(r"\A-?[0-9]+_-?[0-9]+\.[0-9a-f]{12}\.sfmap\.(h5|zip)\Z")


def sweep_orphans(manifest: Path, tileset: TileSet) -> list[str]:
    """Remove what interrupted runs left in the set's tile folder: tile files the manifest
    does not name and temporaries of writers that no longer run. Returns their names; other
    files are never touched."""
    folder = tile_folder(manifest)
    if not folder.is_dir():
        return []
    named = {(manifest.parent / t.path).resolve() for t in tileset.tiles}
    removed = []
    for path in sorted(folder.iterdir()):
        orphan = _TILE_FILE_NAME.match(path.name) and path.resolve() not in named
        if path.is_file() and (orphan or is_stale_temporary(path)):
            path.unlink(missing_ok=True)
            removed.append(path.name)
    return removed


def orphan_warning(removed: list[str]) -> list[str]:
    """The warning for what :func:`sweep_orphans` removed (none when it removed nothing)."""
    if not removed:
        return []
    more = f" and {len(removed) - 3} more" if len(removed) > 3 else ""
    return [(f"removed {len(removed)} file(s) an interrupted run left in the tile folder "
             f"(no manifest names them): {', '.join(removed[:3])}{more}")]


def tile_file_path(manifest: Path, key: str, encoding: str) -> Path:
    i, j = key.split("/")
    suffix = ".sfmap.zip" if encoding == "zip" else ".sfmap.h5"
    return tile_folder(manifest) / f"{i}_{j}.{uuid.uuid4().hex[:12]}{suffix}"


def tile_layout(grid: EnuGrid, positions: NDArray[np.float64]) -> dict[str, tuple[NDArray[np.intp],
                                                                               NDArray[np.intp]]]:
    """``{key: (owned indices, halo indices)}`` of points, each ascending."""
    owners = grid.owner_indices(positions)
    tile_i, tile_j, index, halo = [owners[:, 0]], [owners[:, 1]], [np.arange(len(owners))], \
        [np.zeros(len(owners), bool)]
    h, s = grid.halo_m, grid.size_m
    for di, dj in NEIGHBOURS:
        e0, n0 = (owners[:, 0] + di) * s, (owners[:, 1] + dj) * s
        inside = np.flatnonzero((positions[:, 0] >= e0 - h) & (positions[:, 0] < e0 + s + h)
                                & (positions[:, 1] >= n0 - h) & (positions[:, 1] < n0 + s + h))
        tile_i.append(owners[inside, 0] + di)
        tile_j.append(owners[inside, 1] + dj)
        index.append(inside)
        halo.append(np.ones(len(inside), bool))
    ti, tj, idx, hal = (np.concatenate(a) for a in (tile_i, tile_j, index, halo))
    order = np.lexsort((idx, hal, tj, ti))
    ti, tj, idx, hal = ti[order], tj[order], idx[order].astype(np.intp), hal[order]
    starts = np.flatnonzero(np.r_[True, (ti[1:] != ti[:-1]) | (tj[1:] != tj[:-1])])
    layout = {}
    for a, b in zip(starts.tolist(), np.r_[starts[1:], len(ti)].tolist()):
        layout[grid.key(int(ti[a]), int(tj[a]))] = (idx[a:b][~hal[a:b]], idx[a:b][hal[a:b]])
    return layout


def with_neighbours(grid: EnuGrid, keys: set[str]) -> set[str]:
    """``keys`` and their 8 neighbours."""
    out = set(keys)
    for key in keys:
        i, j = grid.indices(key)
        out.update(grid.key(i + di, j + dj) for di, dj in NEIGHBOURS)
    return out


def load_tiling_inputs(paths: Sequence[Path], stack: ExitStack, datum: Datum | None
                 ) -> tuple[list[SfMap], Datum, NDArray[np.intp], NDArray[np.intp],
                            NDArray[np.float64]]:
    maps = [stack.enter_context(open_map(p)) for p in paths]
    for sfmap in maps:
        if not sfmap.datum.is_geodetic:
            raise TilingError(f"{sfmap.path}: the map is not geo-referenced (datum 'local'); "
                              "tiles are squares of metres in one geodetic datum: run sfmap "
                              "georef first")
    datum = datum or maps[0].datum
    source = np.concatenate([np.zeros(0, np.intp)]
                            + [np.full(len(m), k, np.intp) for k, m in enumerate(maps)])
    rows = np.concatenate([np.zeros(0, np.intp)]
                          + [np.arange(len(m), dtype=np.intp) for m in maps])
    poses = np.concatenate([np.zeros((0, 4, 4))]
                           + [rebased_poses(m.frames.T_world_cam, m.datum, datum) for m in maps])
    return maps, datum, source, rows, poses


def refuse_repeated_ids(maps: Sequence[SfMap], known: dict[str, str] | None = None) -> None:
    seen = dict(known or {})
    for sfmap in maps:
        for frame_id in sfmap.frames.frame_id.astype(str).tolist():
            if frame_id in seen:
                raise TilingError(f"frame id {frame_id!r} occurs in {seen[frame_id]} and "
                                  f"{sfmap.path}; frame ids must be unique across a tile set "
                                  "(merge the two maps first, or rename the frames)")
            seen[frame_id] = str(sfmap.path)


def tile_provenance(operation: str, inputs: Sequence[dict[str, Any]], parameters: dict[str, Any],
           key: str) -> ProvenanceEntry:
    return ProvenanceEntry(operation=operation, time_utc=now_utc(), tool=f"sfmap {operation}",
                           tool_version=__version__, inputs=tuple(inputs),
                           parameters={**parameters, "tile": key}, result={})


def tile_maps(inputs: Sequence[str | os.PathLike[str]], manifest: str | os.PathLike[str], *,
              size_m: float = 500.0, halo_m: float = 30.0, datum: Datum | None = None,
              encoding: str = "hdf5", images: RecodeOptions | None = None,
              overwrite: bool = False, workers: int = 1, scheduler: str | None = None,
              tileset_id: str | None = None,
              progress: Callable[[int], None] | None = None) -> TileSetResult:
    """Split geo-referenced maps into an ENU tile set (spec TILE-6..9) at ``manifest``.

    Tiles are ``size_m`` squares of ``datum`` (default: the first input's); each file holds
    the frames its square owns, then the halo. Frame ids must be unique over the inputs.
    """
    started = time.perf_counter()
    manifest = Path(manifest)
    if manifest.exists() and not overwrite:
        raise TilingError(f"{manifest}: exists; pass --overwrite to replace it")
    if not inputs:
        raise TilingError("no input maps")
    try:
        grid_datum = datum
        with ExitStack() as stack:
            maps, grid_datum, source, rows, poses = load_tiling_inputs([Path(p) for p in inputs],
                                                                 stack, grid_datum)
            grid = EnuGrid(size_m=size_m, halo_m=halo_m, datum=grid_datum)
            refuse_repeated_ids(maps)
            warnings: list[str] = []
            shared_descriptor_sets(maps, (), warnings)  # every tile keeps these, or none
            layout = tile_layout(grid, poses[:, :3, 3])
            paths = tuple(str(m.path) for m in maps)
            described = [{"path": str(m.path), "map_id": m.map_id} for m in maps]
    except FormatError as exc:
        raise TilingError(str(exc)) from None
    parameters = {"size_m": size_m, "halo_m": halo_m,
                  **({"images": asdict(images)} if images is not None else {})}
    tasks = []
    for key in sorted(layout, key=key_order):
        owned, halo = layout[key]
        if len(owned) == 0:
            continue  # a tile of halo frames alone would own nothing
        chosen = np.concatenate([owned, halo])
        files, picks = compact_picks(paths, FramePicks(source[chosen], rows[chosen], poses[chosen]))
        path = str(tile_file_path(manifest, key, encoding))
        tasks.append(TileWriteTask(key, path, files, picks, len(owned), grid_datum,
                                   tile_provenance("tile", described, parameters, key), images))
    results = run_tasks(write_tile, tasks, workers, scheduler, progress)
    tiles = tuple(relative_tile(tile, manifest) for tile, _ in results)
    tileset = TileSet(tileset_id=tileset_id or str(uuid.uuid4()), grid=grid, tiles=tiles,
                      format_version="1.1")
    replaced = _previous_files(manifest) if overwrite else []
    write_tileset_manifest(manifest, tileset, overwrite=overwrite)
    for old in replaced:  # the set it replaced, once the new manifest is in place
        old.unlink(missing_ok=True)
    warnings += orphan_warning(sweep_orphans(manifest, tileset))
    return TileSetResult(
        manifest=str(manifest), operation="tile", tiles=len(tiles),
        tiles_written=[t.key for t in tiles], frames_in=len(source),
        frames_owned=sum(t.owned_count or 0 for t in tiles),
        frames_halo=sum(t.frame_count - (t.owned_count or 0) for t in tiles),
        bytes_written=sum((manifest.parent / t.path).stat().st_size for t in tiles),
        seconds=time.perf_counter() - started, workers=describe_workers(workers, scheduler),
        worker_peak_rss_kb=dict(rss for _, rss in results), warnings=warnings)


def compact_picks(sources: Sequence[str], picks: FramePicks) -> tuple[tuple[str, ...], FramePicks]:
    """Only the files a tile takes frames from, and the picks renumbered into them (a task
    that opened every file would make a pass quadratic in the number of tiles)."""
    used, compact = np.unique(picks.source, return_inverse=True)
    return (tuple(sources[k] for k in used.tolist()),
            FramePicks(compact.astype(np.intp), picks.row, picks.T_world_cam))


def _previous_files(manifest: Path) -> list[Path]:
    """The tile files of the set at ``manifest`` that lie in its tile folder (a manifest that
    cannot be read names none: nothing of it is deleted)."""
    try:
        tileset = TileSet.read(manifest)
    except (FormatError, OSError):
        return []
    folder = tile_folder(manifest).resolve()
    paths = [manifest.parent / t.path for t in tileset.tiles]
    return [p for p in paths if p.resolve().parent == folder]


def key_order(key: str) -> tuple[int, int]:
    i, j = key.split("/")
    return int(j), int(i)


def relative_tile(tile: Tile, manifest: Path) -> Tile:
    from dataclasses import replace

    return replace(tile, path=Path(os.path.relpath(tile.path, manifest.parent)).as_posix())


def write_tileset_manifest(manifest: Path, tileset: TileSet, overwrite: bool) -> None:
    import json

    write_atomically(manifest, (json.dumps(tileset.to_dict(), indent=2) + "\n").encode("utf-8"),
                     overwrite=overwrite)


# -- inspecting -------------------------------------------------------------------------

def owned_rows(tile: Tile) -> NDArray[np.intp] | None:
    """Rows of a tile's own frames (None: all, on a Web-Mercator set)."""
    return None if tile.owned_count is None else np.arange(tile.owned_count, dtype=np.intp)


def tileset_summary(manifest: str | os.PathLike[str]) -> dict[str, Any]:
    """What ``sfmap info`` shows of a tile set, from its manifest and file sizes alone."""
    manifest = Path(manifest)
    try:
        tileset = TileSet.read(manifest)
    except FormatError as exc:
        raise TilingError(str(exc)) from None
    tiles = []
    files = TileFiles(manifest)
    for tile in tileset.tiles:
        path = files.path(tile)
        tiles.append({"key": tile.key, "path": tile.path, "frames": tile.frame_count,
                      "owned": tile.owned_count if tile.owned_count is not None
                      else tile.frame_count,
                      "bytes": path.stat().st_size if path.is_file() else None})
    sizes = [t["bytes"] for t in tiles if t["bytes"] is not None]
    owned = sum(t["owned"] for t in tiles)
    return {"path": str(manifest), "format_version": tileset.format_version,
            "tileset_id": tileset.tileset_id, "grid": tileset.grid.to_dict(),
            "tiles": len(tiles), "frames": owned,
            "halo_copies": sum(t["frames"] - t["owned"] for t in tiles),
            "bytes": sum(sizes), "missing_files": sum(t["bytes"] is None for t in tiles),
            "largest_tile_frames": max((t["frames"] for t in tiles), default=0),
            "bytes_per_frame": sum(sizes) / owned if owned else None, "tile_list": tiles}
