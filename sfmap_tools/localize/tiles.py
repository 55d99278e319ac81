"""Localizing against an ENU tile set, opening only the tiles around the vehicle.

Every tile of an ENU tile set is in the set's one datum, so map poses, the SAS history and the
factor graph's landmarks are in one world frame whichever tiles are open: crossing a border
swaps the map the localizer retrieves from (the tiles within ``window_m`` of the position:
one far from a border, up to four near a corner) and keeps the history and the window. The
position comes, in this order, from the caller's prior (a GNSS fix: latitude, longitude,
radius), from the last fix carried by odometry, or, for the very first query with neither,
from a coarse index of every tile's descriptors (a bounded sample per tile). Open tiles are
kept in a bounded LRU.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera, Datum, Frame, SfMap
from sfmap_format.errors import SfmapError
from sfmap_format.geodesy import geodetic2enu
from sfmap_format.tiles import EnuGrid, Tile, TileFiles, TileSet

from .config import LocalizerConfig, LocalizerError, check_config, check_prior, query_side
from .localizer import LocalizationResult, Localizer, Track
from .retrieval import MapIndex

__all__ = ["TiledLocalizer"]

Array = NDArray[np.float64]
#: Rows per tile in the coarse index used when there is no position at all.
COARSE_ROWS_PER_TILE = 32
#: Tiles the coarse index reads at most: in a larger set a query without a position (no
#: prior, no fix to carry) is localized in the tiles open at the time, with a warning.
MAX_COARSE_TILES = 256


@dataclass(frozen=True)
class _WindowFrames:
    """The frame-table columns the localizer reads, over a window of tiles."""

    frame_id: NDArray[np.str_]
    camera_id: NDArray[np.str_]
    T_world_cam: Array
    has_depth: NDArray[np.bool_]


class TileWindow:
    """The own frames of some open tiles seen as one map (what :class:`Localizer` reads)."""

    def __init__(self, tiles: list[tuple[Tile, SfMap]], datum: Datum, set_name: str) -> None:
        self.keys = tuple(t.key for t, _ in tiles)
        self.datum = datum
        self._maps = [m for _, m in tiles]
        counts = [t.owned_count or 0 for t, _ in tiles]
        self._which = np.concatenate([np.full(c, k, np.intp) for k, c in enumerate(counts)])
        self._row = np.concatenate([np.arange(c, dtype=np.intp) for c in counts])
        tables = [m.frames for m in self._maps]
        self.frames = _WindowFrames(
            np.concatenate([t.frame_id[:c].astype(str) for t, c in zip(tables, counts)]),
            np.concatenate([t.camera_id[:c].astype(str) for t, c in zip(tables, counts)]),
            np.concatenate([t.T_world_cam[:c] for t, c in zip(tables, counts)]),
            np.concatenate([t.has_depth[:c] for t, c in zip(tables, counts)]))
        self.cameras: dict[str, Camera] = {}
        for sfmap in self._maps:
            self.cameras.update(sfmap.cameras)
        self.descriptor_sets = self._maps[0].descriptor_sets
        self._descriptors = np.concatenate([
            np.asarray(m.descriptor_rows(set_name, np.arange(c, dtype=np.intp)), np.float32)
            for m, c in zip(self._maps, counts)])

    def __len__(self) -> int:
        return len(self._row)

    def descriptors(self, name: str) -> NDArray[np.float32]:
        return self._descriptors

    def _at(self, i: int) -> tuple[SfMap, int]:
        return self._maps[int(self._which[i])], int(self._row[i])

    def frame(self, i: int) -> Frame:
        sfmap, row = self._at(i)
        return sfmap.frame(row)

    def image(self, i: int) -> NDArray[np.uint8]:
        sfmap, row = self._at(i)
        return sfmap.image(row)

    def depth(self, i: int) -> Any:
        sfmap, row = self._at(i)
        return sfmap.depth(row)

    def depth_sigma(self, i: int) -> Any:
        sfmap, row = self._at(i)
        return sfmap.depth_sigma(row)

    def close(self) -> None:
        """The tiles belong to the localizer's LRU, which closes them."""


class TiledLocalizer(Localizer):
    """A :class:`Localizer` over an ENU tile set (see the module docstring). The map it
    retrieves from is the tiles within ``window_m`` of the position; ``open_tiles`` says which
    tiles are open, ``max_open_tiles`` (at least 4) bounds them."""

    def __init__(self, files: TileFiles, tileset: TileSet, config: LocalizerConfig, model: Any,
                 set_name: str, extractor: Any, matcher: Any, first: tuple[Tile, SfMap],
                 max_open_tiles: int = 12, window_m: float | None = None) -> None:
        assert isinstance(tileset.grid, EnuGrid)
        self.files = files
        self.manifest = files.manifest
        self.tileset = tileset
        self.grid: EnuGrid = tileset.grid
        self.max_open_tiles = max(4, max_open_tiles)
        #: Tiles whose squares come this near the position are open (default: the halo plus
        #: 50 m, what SAS's history and the match candidates reach beyond a border).
        self.window_m = tileset.grid.halo_m + 50.0 if window_m is None else window_m
        self._open: OrderedDict[str, SfMap] = OrderedDict({first[0].key: first[1]})
        self._tiles = {t.key: t for t in tileset.tiles if (t.owned_count or 0) > 0}
        self._set_name = set_name
        self._coarse: tuple[NDArray[np.float32], list[str]] | None = None
        window = TileWindow([first], self.grid.datum, set_name)
        super().__init__(window, config, model, set_name, extractor, matcher)

    @classmethod
    def open(cls, path: str | os.PathLike[str], config: LocalizerConfig | None = None,
             max_open_tiles: int = 12, cache_dir: Path | None = None,
             window_m: float | None = None) -> TiledLocalizer:
        """Open a tile-set manifest, a file or an ``http(s)://`` URL (tiles are then fetched
        into ``cache_dir``, default :func:`~sfmap_format.remote.default_cache_dir`), and its
        first tile, to check the descriptor set."""
        config = config or LocalizerConfig()
        check_config(config)
        manifest = str(path)
        try:
            tileset = TileSet.read(manifest)
        except SfmapError as exc:
            raise LocalizerError(str(exc)) from None
        files = TileFiles(manifest, cache_dir)
        if not isinstance(tileset.grid, EnuGrid):
            raise LocalizerError(f"{manifest}: a Web-Mercator tile set has tiles in datums of "
                                 "their own; re-tile it with sfmap tile (ENU squares)")
        tiles = [t for t in tileset.tiles if (t.owned_count or 0) > 0]
        if not tiles:
            raise LocalizerError(f"{manifest}: the tile set has no frames")
        first = tiles[0]
        sfmap = _open_tile(files, first)
        try:
            model, name, extractor, matcher = query_side(sfmap, config, manifest)
        except BaseException:
            sfmap.close()
            raise
        return cls(files, tileset, config, model, name, extractor, matcher, (first, sfmap),
                   max_open_tiles, window_m)

    @property
    def open_tiles(self) -> list[str]:
        return list(self._open)

    @property
    def window_tiles(self) -> tuple[str, ...]:
        return self.map.keys  # type: ignore[attr-defined, no-any-return]

    def close(self) -> None:
        for sfmap in self._open.values():
            sfmap.close()
        self._open.clear()

    @property
    def bytes_downloaded(self) -> int:
        """Bytes of tiles fetched from the server so far (0 for a local tile set)."""
        return self.files.bytes_downloaded

    def localize(self, image: NDArray[np.uint8], timestamp_ns: int,
                 odometry: Array | None = None, camera: Camera | None = None,
                 orientation: int = 1, track: Track | None = None, *,
                 prior: tuple[float, float, float] | None = None) -> LocalizationResult:
        """:meth:`Localizer.localize` after moving the window of open tiles to ``prior``
        (latitude, longitude, radius in metres: a GNSS fix; the tiles within the radius
        open), else to the last fix carried by ``odometry``, else (first query) to the tile
        the coarse index ranks first."""
        track = self.track if track is None else track
        centre, radius = self._position(track, odometry, prior)
        if centre is None:
            centre, radius = self._coarse_position(image), 0.0
        if centre is not None:
            self._move_window(centre, radius)
        result = super().localize(image, timestamp_ns, odometry, camera, orientation, track)
        if result.T_world_cam is not None:
            track.last_fix = (result.T_world_cam, None if odometry is None
                              else np.asarray(odometry, np.float64))
        return result

    def _position(self, track: Track, odometry: Array | None,
                  prior: tuple[float, float, float] | None) -> tuple[Array | None, float]:
        if prior is not None:
            lat, lon, radius = check_prior(prior)
            enu = geodetic2enu(lat, lon, self.grid.datum.origin_height_m,
                               *self.grid.datum.origin, crs=self.grid.datum.crs)
            return np.asarray(enu, np.float64)[:2], float(radius)
        if track.last_fix is None:
            return None, 0.0
        T, last_odometry = track.last_fix
        if odometry is not None and last_odometry is not None:
            T = T @ np.linalg.inv(last_odometry) @ np.asarray(odometry, np.float64)
        return T[:2, 3], 0.0

    def _coarse_position(self, image: NDArray[np.uint8]) -> Array | None:
        """The centre of the tile whose sampled descriptors best match the image."""
        if len(self._tiles) == 1:
            return None
        if len(self._tiles) > MAX_COARSE_TILES:  # queries stay in the current window
            self._warn_once("coarse", f"{self.manifest}: a query without a position needs a "
                            f"prior (--prior LAT,LON,RADIUS_M): placing it would read every "
                            f"one of the {len(self._tiles)} tiles (at most {MAX_COARSE_TILES}); "
                            f"it is localized in the tiles open now")
            return None
        if self._coarse is None:
            rows, keys = [], []
            for key, tile in self._tiles.items():
                sfmap = self._tile(key)
                count = tile.owned_count or 0
                pick = np.unique(np.linspace(0, count - 1, min(count, COARSE_ROWS_PER_TILE))
                                 .round().astype(np.intp))
                rows.append(np.asarray(sfmap.descriptor_rows(self._set_name, pick), np.float32))
                keys += [key] * len(pick)
                self._evict(keep=set(self.window_tiles))
            self._coarse = (np.concatenate(rows), keys)
        matrix, keys = self._coarse
        try:
            descriptor = self.model.describe(np.asarray(image))
        except Exception:  # noqa: BLE001 (a bad image is reported by localize itself)
            return None
        best = keys[int(np.argmax(matrix @ np.asarray(descriptor, np.float32)))]
        e0, n0, e1, n1 = self.grid.square(best)
        return np.array([(e0 + e1) / 2, (n0 + n1) / 2])

    def _move_window(self, centre: Array, radius: float) -> None:
        """Make the tiles whose squares come within ``max(window_m, radius)`` of ``centre``
        the map (the owner tile always)."""
        reach = max(self.window_m, radius)
        keys = self._keys_within(np.asarray(centre, np.float64), reach)
        if not keys or tuple(keys) == self.window_tiles:
            return
        if len(keys) > self.max_open_tiles:
            raise LocalizerError(f"{self.manifest}: {len(keys)} tiles lie within {reach:.0f} m "
                                 f"of the position, more than max_open_tiles "
                                 f"({self.max_open_tiles}); give a smaller prior radius")
        tiles = [(self._tiles[k], self._tile(k)) for k in keys]
        window = TileWindow(tiles, self.grid.datum, self._set_name)
        self.map = window  # type: ignore[assignment]
        self.index = MapIndex(window.descriptors(self._set_name), window.frames.T_world_cam)
        self._evict(keep=set(keys))

    def _keys_within(self, centre: Array, reach: float) -> list[str]:
        """Keys of the set's tiles whose squares come within ``reach`` of ``centre`` (the
        owner's always), row by row: from the grid cells around it, or from the list of tiles
        when that is shorter (a wide prior over a sparse set)."""
        (i, j), = self.grid.owner_indices(centre[None]).tolist()
        steps = math.ceil(reach / self.grid.size_m)
        if (2 * steps + 1) ** 2 <= len(self._tiles):
            cells = [(i + di, j + dj) for dj in range(-steps, steps + 1)
                     for di in range(-steps, steps + 1)]
        else:
            cells = sorted((self.grid.indices(k) for k in self._tiles), key=lambda c: (c[1], c[0]))
        keys = []
        for ci, cj in cells:
            key = self.grid.key(ci, cj)
            if key not in self._tiles:
                continue
            e0, n0, e1, n1 = self.grid.square(key)
            gap = math.hypot(max(e0 - centre[0], 0, centre[0] - e1),
                             max(n0 - centre[1], 0, centre[1] - n1))
            if gap <= reach or (ci, cj) == (i, j):
                keys.append(key)
        return keys

    def _tile(self, key: str) -> SfMap:
        if key in self._open:
            self._open.move_to_end(key)
            return self._open[key]
        sfmap = _open_tile(self.files, self._tiles[key])
        theirs, ours = sfmap.descriptor_sets.get(self._set_name), \
            self.map.descriptor_sets[self._set_name]
        if theirs is None or theirs.card.identity != ours.card.identity:
            sfmap.close()
            raise LocalizerError(f"{self.manifest}: tile {key} has no descriptor set "
                                 f"{self._set_name!r} from the model the other tiles use; "
                                 "describe the tile set's maps alike and re-tile")
        self._open[key] = sfmap
        return sfmap

    def _evict(self, keep: set[str]) -> None:
        while len(self._open) > self.max_open_tiles:
            victim = next((k for k in self._open if k not in keep), None)
            if victim is None:
                return
            self._open.pop(victim).close()


def _open_tile(files: TileFiles, tile: Tile) -> SfMap:
    try:
        return files.open(tile)
    except SfmapError as exc:
        raise LocalizerError(f"{files.manifest}: tile {tile.key}: {exc}") from None
