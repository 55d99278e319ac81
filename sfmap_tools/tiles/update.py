"""Merge new maps into an ENU tile set, or sparsify it, in place and tile by tile.

Two passes of independent tile tasks (:mod:`sfmap_tools.common.parallel`):

1. *decide*: each touched tile runs the co-visibility selection of :mod:`sfmap_tools.curate.merge`
   over its own file (owned and halo frames, in time order) followed by the new frames within
   its halo, and keeps the verdict only for the frames it owns. Merging, the tile's frames are
   the map the new ones join; sparsifying, they are selected again. Every frame is so decided
   once, by its owner, whichever worker runs which tile.
2. *write*: every tile whose owned frames or halo changed is written to a new file: its kept
   frames, then the kept frames of its neighbours within its halo.

The manifest is replaced last (atomically) and old tile files are removed after it, so a crash
at any point leaves the previous tile set readable.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfmap_format import SfMap, open_map
from sfmap_format.errors import FormatError
from sfmap_format.tiles import EnuGrid, TileFiles, TileSet

from ..common.framecopy import FramePicks
from ..common.parallel import TaskRunner, describe_workers
from ..common.recode import RecodeOptions
from ..curate.covis import Denominator
from ..curate.merge import (
    MergeError,
    check_without_depth,
    depthless_warning,
    shared_descriptor_sets,
)
from ..curate.policies import parse_policy
from ..curate.selection import FrameInputs, SessionCounts, policy_scores, select_frames
from .write import (
    NEIGHBOURS,
    TileSetResult,
    TileWriteTask,
    TilingError,
    compact_picks,
    key_order,
    load_tiling_inputs,
    orphan_warning,
    peak_rss_of_process,
    refuse_repeated_ids,
    relative_tile,
    sweep_orphans,
    tile_file_path,
    tile_folder,
    tile_layout,
    tile_provenance,
    with_neighbours,
    write_tile,
    write_tileset_manifest,
)

__all__ = ["update_tileset"]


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
    without_depth: str = "keep"


@dataclass(frozen=True)
class _Decision:
    key: str
    #: Kept frames owned by the tile: source (0 the tile's file, k > 0 new map k - 1), row.
    source: NDArray[np.intp]
    row: NDArray[np.intp]
    T_world_cam: NDArray[np.float64]
    frame_id: NDArray[np.str_]
    sessions: dict[str, SessionCounts]
    peak_rss: tuple[str, int]
    #: Kept owned frames that have no depth grid.
    without_depth: int = 0


def _decide_tile(task: _DecideTask) -> _Decision:
    """Pass 1 for one tile: the selection over its halo, verdicts for its own frames."""
    with ExitStack() as stack:
        maps: list[SfMap] = []
        if task.tile_path is not None:
            maps.append(stack.enter_context(open_map(task.tile_path)))
        maps += [stack.enter_context(open_map(p)) for p in task.new_paths]
        frames = FrameInputs(maps, task.grid.datum)
        offset = 0 if task.tile_path is None else 1
        wanted = np.ones(len(frames), bool)
        for k, rows in enumerate(task.new_rows):
            mine = frames.owner == k + offset
            keep = np.zeros(len(maps[k + offset]), bool)
            keep[rows] = True
            wanted[mine] = keep[frames.row[mine]]
        frames.keep(wanted)
        frames.keep(_time_order(frames, has_tile=task.tile_path is not None))
        i, j = task.grid.indices(task.key)
        owners = task.grid.owner_indices(frames.T_world_cam[:, :3, 3])
        owned = (owners[:, 0] == i) & (owners[:, 1] == j)
        sessions = {str(s): SessionCounts() for s in np.unique(frames.session_id[owned])}
        everyone = {str(s): SessionCounts() for s in np.unique(frames.session_id)}
        # Merging, the tile's frames are the map the new ones join (not selected again);
        # sparsifying, every frame is.
        existing = int((frames.owner == 0).sum()) if task.tile_path and task.new_paths else 0
        scores = policy_scores(frames, parse_policy(task.policy))
        selected, _ = select_frames(frames, scores, task.xi, task.radius_m, task.heading_gate_deg,
                                   Denominator(task.denominator), task.occlusion_tolerance,
                                   everyone, None, start=existing,
                                   without_depth=task.without_depth)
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
                         frames.frame_id[keep], sessions, peak_rss_of_process(),
                         int((~frames.has_depth[keep]).sum()))


def _time_order(frames: FrameInputs, has_tile: bool) -> NDArray[np.intp]:
    """Processing order within a tile: its own file by time (then frame id), then the new
    maps in the order given, each in file order (as ``sfmap merge`` takes its inputs)."""
    rank = frames.owner if has_tile else frames.owner + 1
    time_key = np.where(rank == 0, frames.timestamp_ns, 0)
    row_key = np.where(rank == 0, 0, frames.row)
    return np.lexsort((frames.frame_id, row_key, time_key, rank)).astype(np.intp)


@dataclass
class _TileState:
    """What is known of one existing tile during an update: its file and frame ids."""

    key: str
    path: str
    owned_ids: list[str]
    halo_ids: list[str]
    #: Map ids of the maps merged into this tile (from its provenance).
    merged: frozenset[str] = frozenset()


def update_tileset(manifest: str | os.PathLike[str],
                   new_maps: Sequence[str | os.PathLike[str]] = (), *, xi: float = 0.4,
                   policy: str = "incremental", radius_m: float = 20.0,
                   heading_gate_deg: float | None = 90.0, denominator: str = "all",
                   occlusion_tolerance: float | None = None, images: RecodeOptions | None = None,
                   without_depth: str = "keep", workers: int = 1, scheduler: str | None = None,
                   progress: Callable[[int], None] | None = None) -> TileSetResult:
    """Merge ``new_maps`` into the ENU tile set at ``manifest`` in place, or sparsify it
    (no new maps); see the module docstring. Only tiles whose frames change are rewritten.
    ``without_depth`` as :func:`sfmap_tools.curate.merge.merge_maps`'s."""
    started = time.perf_counter()
    manifest = Path(manifest)
    operation = "merge" if new_maps else "sparsify"
    if not 0.0 < xi <= 1.0:
        raise TilingError(f"xi must be in (0, 1], got {xi}")
    check_without_depth(without_depth)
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
    skipped: list[str] = []
    paths = [Path(p) for p in new_maps]
    with ExitStack() as stack:
        while True:
            try:
                maps, _, source, rows, poses = load_tiling_inputs(paths, stack, grid.datum)
            except FormatError as exc:
                raise TilingError(str(exc)) from None
            layout = tile_layout(grid, poses[:, :3, 3]) if len(source) else {}
            touched = set(layout) if new_maps else {t.key for t in tileset.tiles}
            # Only tiles next to a touched one can see their halo change; their halos are
            # made of the tiles next to them.
            check = with_neighbours(grid, touched)
            states = _read_states(manifest, tileset, with_neighbours(grid, check))
            # A map tiled or merged before (a rerun after an interrupted merge that had
            # finished, say)
            # is left out: merging is idempotent, not refused for its repeated frame ids.
            merged = set().union(*(s.merged for s in states.values()))
            again = [m for m in maps if m.map_id in merged]
            if not again:
                break
            skipped += [f"{m.path}: merged into this tile set before (map {m.map_id}); "
                        "skipped" for m in again]
            paths = [Path(m.path) for m in maps if m.map_id not in merged]
            if not paths:
                return _nothing_merged(manifest, tileset, skipped, workers, scheduler,
                                       started)
        new_maps = paths
        known = {fid: f"tile {s.key}" for s in states.values() for fid in s.owned_ids}
        refuse_repeated_ids(maps, known)
        warnings = skipped + _check_descriptor_sets(manifest, states, maps)
        described = [{"path": str(m.path), "map_id": m.map_id} for m in maps]
    decide = []
    for key in sorted(touched, key=key_order):
        owned, halo = layout.get(key, (np.zeros(0, np.intp), np.zeros(0, np.intp)))
        here = np.sort(np.concatenate([owned, halo]))
        state = states.get(key)
        if state is None and len(owned) == 0:
            continue  # new frames only in the halo of a tile that does not exist
        decide.append(_DecideTask(
            key, grid, None if state is None else state.path,
            tuple(str(p) for p in new_maps),
            tuple(rows[here][source[here] == k] for k in range(len(maps))),
            xi, policy, radius_m, heading_gate_deg, denominator, occlusion_tolerance,
            without_depth))
    # one pool of worker processes (or one cluster client) for both passes
    with TaskRunner(workers, scheduler) as runner:
        decisions = {d.key: d for d in runner.run(_decide_tile, decide, progress)}
        sources = [s.path for s in states.values()]
        source_index = {p: n for n, p in enumerate(sources)}
        sources += [str(p) for p in new_maps]
        if without_depth == "drop" and not any(len(d.row) for d in decisions.values()) \
                and operation == "sparsify":
            raise TilingError(f"{manifest}: no frame has depth: --without-depth drop would leave "
                              "an empty tile set; add depth first (sfmap densify) or keep them")
        kept = _kept_frames(states, decisions, source_index, len(sources) - len(new_maps))
        warnings += depthless_warning(sum(d.without_depth for d in decisions.values()),
                                      sum(len(d.row) for d in decisions.values()))
        parameters = {"xi": xi, "policy": policy, "radius_m": radius_m,
                      "heading_gate_deg": heading_gate_deg, "denominator": denominator,
                      "occlusion_tolerance": occlusion_tolerance, "without_depth": without_depth,
                      **({"images": asdict(images)} if images is not None else {})}
        writes = _write_tasks(manifest, grid, states, kept, check, sources, tileset, operation,
                              described, parameters, images)
        written = runner.run(write_tile, writes, progress)
    new_tiles = {t.key: relative_tile(t, manifest) for t, _ in written}
    gone = {k for k in states if k not in kept}
    tiles = tuple(new_tiles.get(t.key, t) for t in tileset.tiles if t.key not in gone) + tuple(
        t for k, t in sorted(new_tiles.items(), key=lambda kv: key_order(kv[0]))
        if tileset.tile(k) is None)
    updated = TileSet(tileset_id=tileset.tileset_id, grid=grid, tiles=tiles,
                      format_version="1.1")
    write_tileset_manifest(manifest, updated, overwrite=True)
    for tile in tileset.tiles:  # after the manifest: a crash before leaves the old set whole
        if tile.key not in new_tiles and tile.key not in gone:
            continue
        old = manifest.parent / tile.path
        if old.parent.resolve() == tile_folder(manifest).resolve():
            old.unlink(missing_ok=True)
    warnings += orphan_warning(sweep_orphans(manifest, updated))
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
        tiles_written=sorted(new_tiles, key=key_order), frames_in=len(source),
        frames_owned=sum(t.owned_count or 0 for t in tiles),
        frames_halo=sum(t.frame_count - (t.owned_count or 0) for t in tiles),
        bytes_written=sum((manifest.parent / t.path).stat().st_size
                          for t in new_tiles.values()),
        seconds=time.perf_counter() - started, workers=describe_workers(workers, scheduler),
        sessions=sessions, worker_peak_rss_kb=rss, warnings=warnings)


def _nothing_merged(manifest: Path, tileset: TileSet, warnings: list[str], workers: int,
                    scheduler: str | None, started: float) -> TileSetResult:
    """The result of a merge whose every map was merged before: the set as it is."""
    return TileSetResult(
        manifest=str(manifest), operation="merge", tiles=len(tileset.tiles), tiles_written=[],
        frames_in=0, frames_owned=sum(t.owned_count or 0 for t in tileset.tiles),
        frames_halo=sum(t.frame_count - (t.owned_count or 0) for t in tileset.tiles),
        bytes_written=0, seconds=time.perf_counter() - started,
        workers=describe_workers(workers, scheduler), warnings=warnings)


def _check_descriptor_sets(manifest: Path, states: dict[str, _TileState],
                           maps: Sequence[SfMap]) -> list[str]:
    """Refuse new maps without the tile set's descriptor sets (made with its parameters): the
    tiles they touch would lose them, and a set whose tiles differ cannot be localized
    against. Sets only the new maps have are dropped, with a warning."""
    tile_path = next((s.path for s in states.values()), None)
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
    files = TileFiles(manifest)
    for tile in tileset.tiles:
        if tile.key not in keys:
            continue
        with files.open(tile) as sfmap:
            path = sfmap.path
            ids = sfmap.frames.frame_id.astype(str).tolist()
            merged = frozenset(str(i.get("map_id")) for entry in sfmap.provenance
                               if entry.operation in ("tile", "merge") for i in entry.inputs
                               if "map_id" in i)
        owned = tile.owned_count or 0
        states[tile.key] = _TileState(tile.key, str(path), ids[:owned], ids[owned:], merged)
    return states


@dataclass
class _Kept:
    """A tile's owned frames after pass 1, as picks into the update's source list."""

    picks: FramePicks
    frame_id: list[str]
    changed: bool


def _kept_frames(states: dict[str, _TileState], decisions: dict[str, _Decision],
                 source_index: dict[str, int], first_new: int) -> dict[str, _Kept]:
    """Each tile's owned frames after pass 1, as picks into the update's sources (the
    existing tile files, then the new maps from ``first_new``); a decided tile left with no
    frame leaves the set."""
    kept: dict[str, _Kept] = {}
    for key, state in states.items():
        if key in decisions:
            continue
        with open_map(state.path, lazy=True) as sfmap:
            owned = np.arange(len(state.owned_ids), dtype=np.intp)
            poses = sfmap.frames.T_world_cam[owned]
        kept[key] = _Kept(FramePicks(np.full(len(owned), source_index[state.path], np.intp),
                                     owned, poses), list(state.owned_ids), changed=False)
    for key, decision in decisions.items():
        state = states.get(key)
        if state is None:  # a new tile: every source is a new map
            mapped = first_new + decision.source
        else:  # source 0 is the tile's own file, k > 0 new map k - 1
            mapped = np.where(decision.source == 0, source_index[state.path],
                              first_new + decision.source - 1)
        ids = decision.frame_id.astype(str).tolist()
        if not ids:
            continue  # every frame it owned was replaced: the tile leaves the set
        changed = state is None or ids != state.owned_ids
        kept[key] = _Kept(FramePicks(mapped.astype(np.intp), decision.row,
                                     decision.T_world_cam), ids, changed)
    return kept


def _write_tasks(manifest: Path, grid: EnuGrid, states: dict[str, _TileState],
                 kept: dict[str, _Kept], check: set[str], sources: list[str],
                 tileset: TileSet, operation: str,
                 described: list[dict[str, Any]], parameters: dict[str, Any],
                 images: RecodeOptions | None) -> list[TileWriteTask]:
    """Pass 2: the tiles whose owned frames or halo changed, each with its new content."""
    tasks = []
    encoding = "zip" if any(t.path.endswith(".zip") for t in tileset.tiles) else "hdf5"
    for key in sorted(check & set(kept), key=key_order):
        own = kept[key]
        i, j = grid.indices(key)
        halo_parts, halo_ids = [], []
        for di, dj in NEIGHBOURS:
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
        files, combined = compact_picks(sources, combined)
        path = str(tile_file_path(manifest, key, encoding))
        tasks.append(TileWriteTask(key, path, files, combined, len(own.picks), grid.datum,
                                   tile_provenance(operation, inputs, parameters, key), images))
    return tasks
