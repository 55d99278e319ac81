"""Tile sets on an ENU square grid: ``sfmap tile``, and merge / sparsify tile by tile.

**Tiling** routes every frame of the inputs to the tile owning its camera centre and, as a
halo copy, to each neighbour whose square grown by ``halo_m`` holds it (spec TILE-6..9). Each
tile is then an independent task that writes one map file.

**Updating** (merge new sessions into a tile set, or sparsify it) runs in two passes of
independent tile tasks:

1. *decide*: each touched tile runs the co-visibility selection of :mod:`sfmap_tools.merge`
   over its own file (owned and halo frames, in time order) followed by the new frames within
   its halo, and keeps the verdict only for the frames it owns. Every frame is so decided
   once, by its owner, whichever worker runs which tile.
2. *write*: every tile whose owned frames or halo changed is written to a new file: its kept
   frames, then the kept frames of its neighbours within its halo.

The manifest is replaced last (atomically) and old tile files are removed after it, so a crash
at any point leaves the previous tile set readable. Tasks run in this process, on Dask's local
process scheduler (``workers > 1``) or on a ``distributed`` cluster (``scheduler`` address);
the result does not depend on which.
"""

from __future__ import annotations

import os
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
from sfmap_format.tiles import EnuGrid, Tile, TileSet, file_sha256
from sfmap_format.writer import now_utc, write_atomically

from .covis import Denominator
from .framecopy import FramePicks, write_frames
from .georef import rebased_poses
from .merge import (
    MergeError,
    SessionCounts,
    _Inputs,
    _scores,
    _select,
    shared_descriptor_sets,
    union_by_id,
)
from .policies import parse_policy
from .recode import RecodeOptions

__all__ = ["TileSetResult", "TilingError", "tile_maps", "update_tileset"]

_NEIGHBOURS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]


class TilingError(ValueError):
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
class _WriteTask:
    key: str
    output: str
    sources: tuple[str, ...]
    picks: FramePicks
    owned_count: int
    datum: Datum
    entry: ProvenanceEntry
    images: RecodeOptions | None


@dataclass(frozen=True)
class _DecideTask:
    key: str
    grid: EnuGrid
    tile_path: str | None          # the tile's current file (None: a new tile)
    new_paths: tuple[str, ...]
    new_rows: tuple[NDArray[np.intp], ...]  # rows of each new map within the tile's halo
    xi: float
    policy: str
    radius_m: float
    heading_gate_deg: float | None
    denominator: str
    occlusion_tolerance: float | None


@dataclass(frozen=True)
class _Decision:
    key: str
    #: Kept frames owned by the tile: source (0 the tile's file, k > 0 new map k - 1), row.
    source: NDArray[np.intp]
    row: NDArray[np.intp]
    T_world_cam: NDArray[np.float64]
    frame_id: NDArray[np.str_]
    sessions: dict[str, SessionCounts]
    pair_checks: int
    peak_rss: tuple[str, int]


def _peak_rss() -> tuple[str, int]:
    return f"{os.uname().nodename}:{os.getpid()}", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _write_tile(task: _WriteTask) -> tuple[Tile, tuple[str, int]]:
    """Write one tile file; its manifest entry."""
    with ExitStack() as stack:
        maps = [stack.enter_context(open_map(p, lazy=True)) for p in task.sources]
        used = set(task.picks.source.tolist())
        warnings: list[str] = []
        shared = shared_descriptor_sets([maps[k] for k in sorted(used)], (), warnings)
        cameras = union_by_id([maps[k] for k in sorted(used)], "cameras", "camera")
        sessions = union_by_id([maps[k] for k in sorted(used)], "sessions", "session")
        used_sessions: set[str] = set()
        for k in used:  # only the picked rows' column: a city-sized input is not read whole
            rows = np.unique(task.picks.row[task.picks.source == k])
            used_sessions.update(maps[k].column("session_id", rows).astype(str).tolist())
        map_id = str(uuid.uuid4())
        write_frames(task.output, maps, task.picks, task.datum, cameras=cameras,
                     sessions=[s for s in sessions if s.session_id in used_sessions],
                     descriptor_sets=shared, entry=task.entry, images=task.images,
                     map_id=map_id)
    with open_map(task.output, lazy=True) as written:  # the extent as a reader computes it
        stored = np.asarray(written.frames.t_world_cam, np.float64)
    lat, lon, _ = enu2geodetic(stored, *task.datum.origin, crs=task.datum.crs)
    tile = Tile(key=task.key, path=task.output, sha256=file_sha256(Path(task.output)),
                map_id=map_id, frame_count=len(task.picks), owned_count=task.owned_count,
                extent=(float(lat.min()), float(lon.min()), float(lat.max()), float(lon.max())))
    return tile, _peak_rss()


def _decide_tile(task: _DecideTask) -> _Decision:
    """Pass 1 for one tile: the selection over its halo, verdicts for its own frames."""
    with ExitStack() as stack:
        maps: list[SfMap] = []
        if task.tile_path is not None:
            maps.append(stack.enter_context(open_map(task.tile_path)))
        maps += [stack.enter_context(open_map(p)) for p in task.new_paths]
        frames = _Inputs(maps, task.grid.datum)
        offset = 0 if task.tile_path is None else 1
        wanted = np.ones(len(frames), bool)
        for k, rows in enumerate(task.new_rows):
            mine = frames.owner == k + offset
            keep = np.zeros(len(maps[k + offset]), bool)
            keep[rows] = True
            wanted[mine] = keep[frames.row[mine]]
        frames.keep(wanted)
        order = _time_order(frames, has_tile=task.tile_path is not None)
        for name in ("owner", "row", "T_world_cam", "session_id", "timestamp_ns", "frame_id"):
            setattr(frames, name, getattr(frames, name)[order])
        i, j = task.grid.indices(task.key)
        owners = task.grid.owner_indices(frames.T_world_cam[:, :3, 3])
        owned = (owners[:, 0] == i) & (owners[:, 1] == j)
        sessions = {str(s): SessionCounts() for s in np.unique(frames.session_id[owned])}
        everyone = {str(s): SessionCounts() for s in np.unique(frames.session_id)}
        # Merging, the tile's frames are the map the new ones join (not selected again);
        # sparsifying, every frame is.
        existing = int((frames.owner == 0).sum()) if task.tile_path and task.new_paths else 0
        selected, checks = _select(frames, _scores(frames, parse_policy(task.policy)), task.xi,
                                   task.radius_m, task.heading_gate_deg,
                                   Denominator(task.denominator), task.occlusion_tolerance,
                                   everyone, None, start=existing)
        for index in np.flatnonzero(owned).tolist():
            counts = sessions[str(frames.session_id[index])]
            counts.frames_in += 1
            if index < existing:  # already in the map: kept unless replaced
                counts.added += 1
                counts.replaced += 0 if selected[index] else 1
            elif selected[index]:
                counts.added += 1
            else:
                counts.discarded += 1
        keep = np.flatnonzero(owned & selected)
        return _Decision(task.key, frames.owner[keep].astype(np.intp),
                         frames.row[keep].astype(np.intp), frames.T_world_cam[keep],
                         frames.frame_id[keep], sessions, checks, _peak_rss())


def _time_order(frames: _Inputs, has_tile: bool) -> NDArray[np.intp]:
    """Processing order within a tile: its own file by time (then frame id), then the new
    maps in the order given, each in file order (as ``sfmap merge`` takes its inputs)."""
    rank = frames.owner if has_tile else frames.owner + 1
    time_key = np.where(rank == 0, frames.timestamp_ns, 0)
    row_key = np.where(rank == 0, 0, frames.row)
    return np.lexsort((frames.frame_id, row_key, time_key, rank)).astype(np.intp)


# -- running tasks ----------------------------------------------------------------------

def _run_tasks(function: Callable[[Any], Any], tasks: Sequence[Any], workers: int,
               scheduler: str | None, progress: Callable[[int], None] | None) -> list[Any]:
    """``[function(t) for t in tasks]``, in this process, on Dask's process scheduler or on a
    ``distributed`` cluster; results in task order."""
    if not tasks:
        return []
    if scheduler is None and workers <= 1:
        out = []
        for task in tasks:
            out.append(function(task))
            if progress is not None:
                progress(1)
        return out
    try:
        import dask
    except ImportError:
        raise TilingError("parallel tile tasks need Dask: pip install 'sfmap[scale]' (or run "
                          "with --workers 1)") from None
    if scheduler is not None:
        try:
            from distributed import Client, as_completed
        except ImportError:
            raise TilingError("--scheduler needs dask.distributed: pip install "
                              "'sfmap[scale]'") from None
        try:
            client = Client(scheduler, timeout=30)
        except OSError as exc:
            raise TilingError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        with client:
            futures = client.map(function, tasks, pure=False)
            for _ in as_completed(futures):
                if progress is not None:
                    progress(1)
            return client.gather(futures)
    from dask.callbacks import Callback

    class _Ticks(Callback):  # type: ignore[misc]
        def _posttask(self, key: Any, result: Any, dsk: Any, state: Any, worker_id: Any
                      ) -> None:
            if progress is not None and isinstance(key, tuple | str) and "tile-" in str(key):
                progress(1)

    delayed = [dask.delayed(function, pure=False)(t, dask_key_name=f"tile-{n}")
               for n, t in enumerate(tasks)]
    with _Ticks():
        return list(dask.compute(*delayed, scheduler="processes", num_workers=workers))


def _describe_workers(workers: int, scheduler: str | None) -> str:
    if scheduler is not None:
        return f"distributed {scheduler}"
    return "in-process" if workers <= 1 else f"dask processes x{workers}"


# -- tiling -----------------------------------------------------------------------------

def _tile_dir(manifest: Path) -> Path:
    name = manifest.name
    stem = name[:-len(".sfmap-tiles.json")] if name.endswith(".sfmap-tiles.json") \
        else manifest.stem
    return manifest.parent / f"{stem}.tiles"


def _tile_file(manifest: Path, key: str, encoding: str) -> Path:
    i, j = key.split("/")
    suffix = ".sfmap.zip" if encoding == "zip" else ".sfmap.h5"
    return _tile_dir(manifest) / f"{i}_{j}.{uuid.uuid4().hex[:12]}{suffix}"


def _layout(grid: EnuGrid, positions: NDArray[np.float64]) -> dict[str, tuple[NDArray[np.intp],
                                                                               NDArray[np.intp]]]:
    """``{key: (owned indices, halo indices)}`` of points, each ascending."""
    owners = grid.owner_indices(positions)
    tile_i, tile_j, index, halo = [owners[:, 0]], [owners[:, 1]], [np.arange(len(owners))], \
        [np.zeros(len(owners), bool)]
    h, s = grid.halo_m, grid.size_m
    for di, dj in _NEIGHBOURS:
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


def _around(grid: EnuGrid, keys: set[str]) -> set[str]:
    """``keys`` and their 8 neighbours."""
    out = set(keys)
    for key in keys:
        i, j = grid.indices(key)
        out.update(grid.key(i + di, j + dj) for di, dj in _NEIGHBOURS)
    return out


def _load_inputs(paths: Sequence[Path], stack: ExitStack, datum: Datum | None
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


def _refuse_repeated_ids(maps: Sequence[SfMap], known: dict[str, str] | None = None) -> None:
    seen = dict(known or {})
    for sfmap in maps:
        for frame_id in sfmap.frames.frame_id.astype(str).tolist():
            if frame_id in seen:
                raise TilingError(f"frame id {frame_id!r} occurs in {seen[frame_id]} and "
                                  f"{sfmap.path}; frame ids must be unique across a tile set "
                                  "(merge the two maps first, or rename the frames)")
            seen[frame_id] = str(sfmap.path)


def _entry(operation: str, inputs: Sequence[dict[str, Any]], parameters: dict[str, Any],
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
            maps, grid_datum, source, rows, poses = _load_inputs([Path(p) for p in inputs],
                                                                 stack, grid_datum)
            grid = EnuGrid(size_m=size_m, halo_m=halo_m, datum=grid_datum)
            _refuse_repeated_ids(maps)
            warnings: list[str] = []
            shared_descriptor_sets(maps, (), warnings)  # every tile keeps these, or none
            layout = _layout(grid, poses[:, :3, 3])
            paths = tuple(str(m.path) for m in maps)
            described = [{"path": str(m.path), "map_id": m.map_id} for m in maps]
    except FormatError as exc:
        raise TilingError(str(exc)) from None
    parameters = {"size_m": size_m, "halo_m": halo_m,
                  **({"images": asdict(images)} if images is not None else {})}
    tasks = []
    for key in sorted(layout, key=_key_order):
        owned, halo = layout[key]
        if len(owned) == 0:
            continue  # a tile of halo frames alone would own nothing
        chosen = np.concatenate([owned, halo])
        files, picks = _compact(paths, FramePicks(source[chosen], rows[chosen], poses[chosen]))
        tasks.append(_WriteTask(key, str(_tile_file(manifest, key, encoding)), files, picks,
                                len(owned), grid_datum, _entry("tile", described, parameters,
                                                               key), images))
    results = _run_tasks(_write_tile, tasks, workers, scheduler, progress)
    tiles = tuple(_relative(tile, manifest) for tile, _ in results)
    tileset = TileSet(tileset_id=tileset_id or str(uuid.uuid4()), grid=grid, tiles=tiles,
                      format_version="1.1")
    replaced = _previous_files(manifest) if overwrite else []
    _write_manifest(manifest, tileset, overwrite=overwrite)
    for old in replaced:  # the set it replaced, once the new manifest is in place
        old.unlink(missing_ok=True)
    return TileSetResult(
        manifest=str(manifest), operation="tile", tiles=len(tiles),
        tiles_written=[t.key for t in tiles], frames_in=len(source),
        frames_owned=sum(t.owned_count or 0 for t in tiles),
        frames_halo=sum(t.frame_count - (t.owned_count or 0) for t in tiles),
        bytes_written=sum((manifest.parent / t.path).stat().st_size for t in tiles),
        seconds=time.perf_counter() - started, workers=_describe_workers(workers, scheduler),
        worker_peak_rss_kb=dict(rss for _, rss in results), warnings=warnings)


def _compact(sources: Sequence[str], picks: FramePicks) -> tuple[tuple[str, ...], FramePicks]:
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
    folder = _tile_dir(manifest).resolve()
    paths = [manifest.parent / t.path for t in tileset.tiles]
    return [p for p in paths if p.resolve().parent == folder]


def _key_order(key: str) -> tuple[int, int]:
    i, j = key.split("/")
    return int(j), int(i)


def _relative(tile: Tile, manifest: Path) -> Tile:
    from dataclasses import replace

    return replace(tile, path=Path(os.path.relpath(tile.path, manifest.parent)).as_posix())


def _write_manifest(manifest: Path, tileset: TileSet, overwrite: bool) -> None:
    import json

    write_atomically(manifest, (json.dumps(tileset.to_dict(), indent=2) + "\n").encode("utf-8"),
                     overwrite=overwrite)


# -- updating ---------------------------------------------------------------------------

@dataclass
class _TileState:
    """What is known of one tile during an update (its file's frames, or a new tile's)."""

    key: str
    path: str | None
    owned_ids: list[str]
    halo_ids: list[str]


def update_tileset(manifest: str | os.PathLike[str],
                   new_maps: Sequence[str | os.PathLike[str]] = (), *, xi: float = 0.4,
                   policy: str = "incremental", radius_m: float = 20.0,
                   heading_gate_deg: float | None = 90.0, denominator: str = "all",
                   occlusion_tolerance: float | None = None, images: RecodeOptions | None = None,
                   workers: int = 1, scheduler: str | None = None,
                   progress: Callable[[int], None] | None = None) -> TileSetResult:
    """Merge ``new_maps`` into the ENU tile set at ``manifest`` in place, or sparsify it
    (no new maps); see the module docstring. Only tiles whose frames change are rewritten."""
    started = time.perf_counter()
    manifest = Path(manifest)
    operation = "merge" if new_maps else "sparsify"
    if not 0.0 < xi <= 1.0:
        raise TilingError(f"xi must be in (0, 1], got {xi}")
    if images is not None and images.changes_depth:
        raise TilingError("merge and sparsify recode images only")
    if callable(policy):
        raise TilingError("tile-set updates take a policy by name (tasks run in other "
                          "processes)")
    parse_policy(policy)
    try:
        tileset = TileSet.read(manifest)
    except FormatError as exc:
        raise TilingError(str(exc)) from None
    grid = tileset.grid
    if not isinstance(grid, EnuGrid):
        raise TilingError(f"{manifest}: a Web-Mercator tile set (format 1.0) has no halo; "
                          "re-tile its maps with sfmap tile")
    if grid.halo_m < radius_m:
        raise TilingError(f"{manifest}: the halo ({grid.halo_m} m) is narrower than the "
                          f"neighbour radius ({radius_m} m): frames near a border would miss "
                          "candidates; re-tile with --halo >= the radius or lower --radius")
    with ExitStack() as stack:
        try:
            maps, _, source, rows, poses = _load_inputs([Path(p) for p in new_maps], stack,
                                                        grid.datum)
        except FormatError as exc:
            raise TilingError(str(exc)) from None
        layout = _layout(grid, poses[:, :3, 3]) if len(source) else {}
        touched = set(layout) if new_maps else {t.key for t in tileset.tiles}
        # Only tiles next to a touched one can see their halo change; their halos are
        # made of the tiles next to them.
        check = _around(grid, touched)
        states = _read_states(manifest, tileset, _around(grid, check))
        known = {fid: f"tile {s.key}" for s in states.values() for fid in s.owned_ids}
        _refuse_repeated_ids(maps, known)
        warnings = _check_descriptor_sets(manifest, states, maps)
        described = [{"path": str(m.path), "map_id": m.map_id} for m in maps]
    decide = []
    for key in touched:
        owned, halo = layout.get(key, (np.zeros(0, np.intp), np.zeros(0, np.intp)))
        here = np.sort(np.concatenate([owned, halo]))
        state = states.get(key)
        if state is None and len(owned) == 0:
            continue  # new frames only in the halo of a tile that does not exist
        decide.append(_DecideTask(
            key, grid, None if state is None else state.path,
            tuple(str(p) for p in new_maps),
            tuple(rows[here][source[here] == k] for k in range(len(maps))),
            xi, policy, radius_m, heading_gate_deg, denominator, occlusion_tolerance))
    decisions = {d.key: d for d in _run_tasks(_decide_tile, decide, workers, scheduler,
                                              progress)}
    sources = [s.path for s in states.values() if s.path is not None]
    source_index = {p: n for n, p in enumerate(sources)}
    sources += [str(p) for p in new_maps]
    kept = _kept_frames(states, decisions, source_index, len(sources) - len(new_maps), grid)
    parameters = {"xi": xi, "policy": policy, "radius_m": radius_m,
                  "heading_gate_deg": heading_gate_deg, "denominator": denominator,
                  "occlusion_tolerance": occlusion_tolerance,
                  **({"images": asdict(images)} if images is not None else {})}
    writes = _write_tasks(manifest, grid, states, kept, check, sources, tileset, operation,
                          described, parameters, images)
    written = _run_tasks(_write_tile, writes, workers, scheduler, progress)
    new_tiles = {t.key: _relative(t, manifest) for t, _ in written}
    gone = {k for k in states if k not in kept}
    tiles = tuple(new_tiles.get(t.key, t) for t in tileset.tiles if t.key not in gone) + tuple(
        t for k, t in sorted(new_tiles.items(), key=lambda kv: _key_order(kv[0]))
        if tileset.tile(k) is None)
    updated = TileSet(tileset_id=tileset.tileset_id, grid=grid, tiles=tiles,
                      format_version="1.1")
    _write_manifest(manifest, updated, overwrite=True)
    for tile in tileset.tiles:  # after the manifest: a crash before leaves the old set whole
        if tile.key not in new_tiles and tile.key not in gone:
            continue
        old = manifest.parent / tile.path
        if old.parent.resolve() == _tile_dir(manifest).resolve():
            old.unlink(missing_ok=True)
    sessions: dict[str, SessionCounts] = {}
    for decision in decisions.values():
        for name, counts in decision.sessions.items():
            total = sessions.setdefault(name, SessionCounts())
            total.frames_in += counts.frames_in
            total.added += counts.added
            total.replaced += counts.replaced
            total.discarded += counts.discarded
    rss = dict(d.peak_rss for d in decisions.values())
    for _, (node, kb) in written:
        rss[node] = max(rss.get(node, 0), kb)
    return TileSetResult(
        manifest=str(manifest), operation=operation, tiles=len(tiles),
        tiles_written=sorted(new_tiles, key=_key_order), frames_in=len(source),
        frames_owned=sum(t.owned_count or 0 for t in tiles),
        frames_halo=sum(t.frame_count - (t.owned_count or 0) for t in tiles),
        bytes_written=sum((manifest.parent / t.path).stat().st_size
                          for t in new_tiles.values()),
        seconds=time.perf_counter() - started, workers=_describe_workers(workers, scheduler),
        sessions=sessions, worker_peak_rss_kb=rss, warnings=warnings)


def _check_descriptor_sets(manifest: Path, states: dict[str, _TileState],
                           maps: Sequence[SfMap]) -> list[str]:
    """Refuse new maps without the tile set's descriptor sets (made with its parameters): the
    tiles they touch would lose them, and a set whose tiles differ cannot be localized
    against. Sets only the new maps have are dropped, with a warning."""
    tile_path = next((s.path for s in states.values() if s.path is not None), None)
    if tile_path is None or not maps:
        return []
    warnings: list[str] = []
    with open_map(tile_path, lazy=True) as tile:
        for sfmap in maps:
            try:
                shared = shared_descriptor_sets([tile, sfmap], list(tile.descriptor_sets), [])
            except MergeError:
                missing = [n for n in tile.descriptor_sets
                           if n not in shared_descriptor_sets([tile, sfmap], (), [])]
                raise TilingError(
                    f"{sfmap.path}: has no descriptor set {', '.join(map(repr, missing))} made "
                    f"with the tile set's parameters; describe it with them first: sfmap "
                    f"describe {sfmap.path} --like {manifest} -o DESCRIBED") from None
            extra = sorted(set(sfmap.descriptor_sets) - set(shared))
            if extra:
                warnings.append(f"{sfmap.path}: descriptor set(s) {', '.join(extra)} are not "
                                "in the tile set; dropped")
    return warnings


def _read_states(manifest: Path, tileset: TileSet, keys: set[str]) -> dict[str, _TileState]:
    """The frame ids of the tiles in ``keys`` that the set has."""
    states = {}
    for tile in tileset.tiles:
        if tile.key not in keys:
            continue
        path = manifest.parent / tile.path
        with open_map(path, lazy=True) as sfmap:
            if sfmap.map_id != tile.map_id:
                raise TilingError(f"{path}: map id {sfmap.map_id} is not the tile set's "
                                  f"{tile.map_id} for tile {tile.key} (validate the tile set)")
            ids = sfmap.frames.frame_id.astype(str).tolist()
        owned = tile.owned_count or 0
        states[tile.key] = _TileState(tile.key, str(path), ids[:owned], ids[owned:])
    return states


@dataclass
class _Kept:
    """A tile's owned frames after pass 1, as picks into the update's source list."""

    picks: FramePicks
    frame_id: list[str]
    changed: bool


def _kept_frames(states: dict[str, _TileState], decisions: dict[str, _Decision],
                 source_index: dict[str, int], first_new: int, grid: EnuGrid
                 ) -> dict[str, _Kept]:
    kept: dict[str, _Kept] = {}
    for key, state in states.items():
        if key in decisions:
            continue
        assert state.path is not None
        with open_map(state.path, lazy=True) as sfmap:
            owned = np.arange(len(state.owned_ids), dtype=np.intp)
            poses = sfmap.frames.T_world_cam[owned]
        kept[key] = _Kept(FramePicks(np.full(len(owned), source_index[state.path], np.intp),
                                     owned, poses), list(state.owned_ids), changed=False)
    for key, decision in decisions.items():
        state = states.get(key)
        mapped = np.array([source_index[state.path] if s == 0 and state is not None
                           and state.path is not None
                           else first_new + s - (0 if state is None else 1)
                           for s in decision.source.tolist()], np.intp)
        ids = decision.frame_id.astype(str).tolist()
        if not ids:
            continue  # every frame it owned was replaced: the tile leaves the set
        changed = state is None or ids != state.owned_ids
        kept[key] = _Kept(FramePicks(mapped, decision.row, decision.T_world_cam), ids, changed)
    return kept


def _write_tasks(manifest: Path, grid: EnuGrid, states: dict[str, _TileState],
                 kept: dict[str, _Kept], check: set[str], sources: list[str],
                 tileset: TileSet, operation: str,
                 described: list[dict[str, Any]], parameters: dict[str, Any],
                 images: RecodeOptions | None) -> list[_WriteTask]:
    """Pass 2: the tiles whose owned frames or halo changed, each with its new content."""
    tasks = []
    encoding = "zip" if any(t.path.endswith(".zip") for t in tileset.tiles) else "hdf5"
    for key in sorted(check & set(kept), key=_key_order):
        own = kept[key]
        i, j = grid.indices(key)
        halo_parts, halo_ids = [], []
        for di, dj in _NEIGHBOURS:
            other = kept.get(grid.key(i + di, j + dj))
            if other is None or len(other.picks) == 0:
                continue
            inside = np.flatnonzero(grid.in_halo(key, other.picks.T_world_cam[:, :3, 3]))
            halo_parts.append((other, inside))
            halo_ids += [other.frame_id[n] for n in inside.tolist()]
        state = states.get(key)
        if not own.changed and state is not None and sorted(halo_ids) == sorted(state.halo_ids):
            continue
        picks = [own.picks] + [FramePicks(o.picks.source[n], o.picks.row[n],
                                          o.picks.T_world_cam[n]) for o, n in halo_parts]
        combined = FramePicks(np.concatenate([p.source for p in picks]),
                              np.concatenate([p.row for p in picks]),
                              np.concatenate([p.T_world_cam for p in picks]))
        inputs = [{"path": str(manifest), "tileset_id": tileset.tileset_id}, *described]
        files, combined = _compact(sources, combined)
        tasks.append(_WriteTask(key, str(_tile_file(manifest, key, encoding)), files, combined,
                                len(own.picks), grid.datum,
                                _entry(operation, inputs, parameters, key), images))
    return tasks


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
    for tile in tileset.tiles:
        path = manifest.parent / tile.path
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
