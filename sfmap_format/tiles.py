"""Tile sets: one logical map spread over many map files (spec TILE).

A tile-set manifest (``*.sfmap-tiles.json``) lists map files on a grid, each with its relative
path, SHA-256, map id, frame count and the lat/lon extent of its frames. Two grids:

- ``enu`` (version 1.1, what ``sfmap tile`` writes): squares of ``size_m`` in the set's one
  datum; every tile is in that datum, owns the frames inside its square (listed first) and
  carries a halo of its neighbours' frames within ``halo_m``, so a tile alone is enough to
  judge co-visibility at its border and poses of all tiles share one frame.
- ``web-mercator-xyz`` (version 1.0): ``z/x/y`` slippy tiles (EPSG:3857, OpenStreetMap's
  convention), each holding the frames inside it, in a datum of its own.

A localizer picks the tiles near a position with :meth:`TileSet.tiles_near`.
"""

from __future__ import annotations

import collections
import functools
import json
import math
import os
import re
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._json import Fields, brief
from ._layout import file_sha256
from ._zip import check_member_name
from .errors import FormatError, SfmapError
from .geodesy import enu2geodetic, geodetic2enu
from .manifest import parse_version
from .model import Datum
from .reader import SfMap, open_map
from .validate import ValidationReport

__all__ = [
    "TILESET_FORMAT",
    "EnuGrid",
    "MercatorGrid",
    "Tile",
    "TileFiles",
    "TileSet",
    "file_sha256",
    "index_tiles",
    "is_tileset_path",
    "tile_bounds",
    "tile_key",
    "validate_tileset",
]

TILESET_FORMAT = "sfmap-tileset"
_KEY = re.compile(r"^(\d{1,2})/(\d+)/(\d+)$")
_ENU_KEY = re.compile(r"^(-?\d{1,9})/(-?\d{1,9})$")
#: The tile sides an ENU grid may have (TILE-6): a metre to ten thousand kilometres.
MIN_TILE_SIZE_M, MAX_TILE_SIZE_M = 1.0, 1e7
#: Frames may lie this far (degrees, about 1 m) outside their tile's bounds (rounding at edges).
_EDGE_TOLERANCE_DEG = 1e-5


def tile_key(lat: float, lon: float, zoom: int) -> str:
    """The ``z/x/y`` key of the Web-Mercator tile that contains ``(lat, lon)``."""
    n = 2 ** zoom
    x = math.floor((lon + 180.0) / 360.0 * n)
    lat_rad = math.radians(max(min(lat, 85.05112878), -85.05112878))
    y = math.floor((1.0 - math.asinh(math.tan(lat_rad)) / math.pi) / 2.0 * n)
    return f"{zoom}/{min(max(x, 0), n - 1)}/{min(max(y, 0), n - 1)}"


def tile_bounds(key: str) -> tuple[float, float, float, float]:
    """``(min_lat, min_lon, max_lat, max_lon)`` of a ``z/x/y`` tile."""
    match = _KEY.match(key)
    if not match:
        raise ValueError(f"tile key {key!r} is not z/x/y")
    z, x, y = (int(g) for g in match.groups())
    n = 2 ** z

    def lat(row: int) -> float:
        return math.degrees(math.atan(math.sinh(math.pi * (1 - 2 * row / n))))

    return lat(y + 1), x / n * 360.0 - 180.0, lat(y), (x + 1) / n * 360.0 - 180.0


@dataclass(frozen=True)
class MercatorGrid:
    """Web-Mercator XYZ tiles at one zoom (format 1.0): each tile holds the frames inside it."""

    zoom: int
    scheme: str = "web-mercator-xyz"

    def to_dict(self) -> dict[str, Any]:
        return {"scheme": self.scheme, "zoom": self.zoom}


@dataclass(frozen=True)
class EnuGrid:
    """Square tiles of ``size_m`` in one ENU frame (format 1.1, spec TILE-6..9).

    Tile ``"i/j"`` covers east ``[i * size_m, (i + 1) * size_m)`` and north ``[j * size_m,
    (j + 1) * size_m)`` of ``datum``; it *owns* the frames whose camera centre lies there and
    also holds, after them, a *halo*: copies of the frames owned by other tiles within
    ``halo_m`` of its square, so co-visibility across a border is never missed.
    """

    size_m: float
    halo_m: float
    datum: Datum
    scheme: str = "enu"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.size_m) and MIN_TILE_SIZE_M <= self.size_m <= MAX_TILE_SIZE_M):
            raise FormatError(f"tile size {self.size_m} m is not in {MIN_TILE_SIZE_M:g}.."
                              f"{MAX_TILE_SIZE_M:g} m", requirement="TILE-6",
                              location="tileset.grid.size_m")
        if not (math.isfinite(self.halo_m) and 0 <= self.halo_m < self.size_m):
            raise FormatError(f"halo {self.halo_m} m must be in [0, size_m)",
                              requirement="TILE-6", location="tileset.grid.halo_m")
        if not self.datum.is_geodetic:
            raise FormatError("a tile set's datum must be geodetic", requirement="TILE-6",
                              location="tileset.grid.datum")

    def to_dict(self) -> dict[str, Any]:
        return {"scheme": self.scheme, "size_m": self.size_m, "halo_m": self.halo_m,
                "datum": self.datum.to_dict()}

    def owner_indices(self, east_north: NDArray[np.floating]) -> NDArray[np.int64]:
        """``(N, 2)`` integer tile indices of the tiles owning points ``(N, 2+)``."""
        return np.floor(np.asarray(east_north, np.float64)[:, :2] / self.size_m).astype(np.int64)

    def key(self, i: int, j: int) -> str:
        return f"{int(i)}/{int(j)}"

    def indices(self, key: str) -> tuple[int, int]:
        match = _ENU_KEY.match(key)
        if not match:
            raise ValueError(f"tile key {key!r} is not i/j")
        return int(match.group(1)), int(match.group(2))

    def square(self, key: str) -> tuple[float, float, float, float]:
        """``(min_e, min_n, max_e, max_n)`` of a tile's square (metres, in the datum)."""
        i, j = self.indices(key)
        return i * self.size_m, j * self.size_m, (i + 1) * self.size_m, (j + 1) * self.size_m

    def in_halo(self, key: str, east_north: NDArray[np.floating]) -> NDArray[np.bool_]:
        """Which points lie within the square grown by ``halo_m`` (the square included)."""
        e0, n0, e1, n1 = self.square(key)
        p = np.asarray(east_north, np.float64)
        h = self.halo_m
        return ((p[:, 0] >= e0 - h) & (p[:, 0] < e1 + h)
                & (p[:, 1] >= n0 - h) & (p[:, 1] < n1 + h))

    def keys_holding(self, east_north: NDArray[np.floating]) -> list[list[str]]:
        """For each point: its owner's key first, then the tiles whose halo holds it."""
        owners = self.owner_indices(east_north)
        out = []
        for (i, j), p in zip(owners.tolist(), np.asarray(east_north, np.float64)[:, :2]):
            keys = [self.key(i, j)]
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    if (di or dj) and self.in_halo(self.key(i + di, j + dj), p[None])[0]:
                        keys.append(self.key(i + di, j + dj))
            out.append(keys)
        return out


Grid = MercatorGrid | EnuGrid


@dataclass(frozen=True, kw_only=True)
class Tile:
    key: str
    path: str
    sha256: str
    map_id: str
    frame_count: int
    extent: tuple[float, float, float, float]  # min_lat, min_lon, max_lat, max_lon
    #: ENU grids: the first ``owned_count`` frames are the tile's own, the rest its halo.
    owned_count: int | None = None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "key": self.key, "path": self.path, "sha256": self.sha256, "map_id": self.map_id,
            "frame_count": self.frame_count,
            "extent": dict(zip(("min_lat", "min_lon", "max_lat", "max_lon"), self.extent))}
        if self.owned_count is not None:
            out["owned_count"] = self.owned_count
        return out

    @classmethod
    def from_dict(cls, data: Any, index: int, grid: Grid) -> Tile:
        enu = isinstance(grid, EnuGrid)
        tile = _plain_tile(data, enu)
        return tile if tile is not None else cls._checked(data, index, enu)

    @classmethod
    def _checked(cls, data: Any, index: int, enu: bool) -> Tile:
        """A tile entry read field by field: what is wrong, named precisely."""
        f = Fields(data, f"tiles[{index}]", "TILE-1")
        extent = Fields(f.object("extent"), f"tiles[{index}].extent", "TILE-1")
        path = f.str("path")
        reason = check_member_name(path)
        if reason:  # a manifest names files inside its own folder only
            raise f.error("path", f"tile path {brief(path)} {reason}", "TILE-2")
        tile = cls(key=f.str("key"), path=path, sha256=f.str("sha256"),
                   map_id=f.str("map_id"), frame_count=f.int("frame_count", minimum=0),
                   extent=(extent.float("min_lat"), extent.float("min_lon"),
                           extent.float("max_lat"), extent.float("max_lon")),
                   owned_count=f.int("owned_count", minimum=0) if enu else None)
        extent.done()
        f.done()
        if not (_ENU_KEY if enu else _KEY).match(tile.key):
            raise f.error("key", f"tile key {brief(tile.key)} is not {'i/j' if enu else 'z/x/y'}")
        if tile.owned_count is not None and tile.owned_count > tile.frame_count:
            raise f.error("owned_count", f"{tile.owned_count} owned frames of "
                          f"{tile.frame_count}", "TILE-7")
        return tile


_TILE_FIELDS = frozenset({"key", "path", "sha256", "map_id", "frame_count", "extent"})
_EXTENT_FIELDS = ("min_lat", "min_lon", "max_lat", "max_lon")


def _plain_tile(data: Any, enu: bool) -> Tile | None:
    """A tile entry that is exactly as the spec says, checked in one pass (a manifest holds
    up to a few hundred thousand); None for anything else, which the field-by-field reader
    then explains."""
    if type(data) is not dict or data.keys() != (_TILE_FIELDS | {"owned_count"} if enu
                                                 else _TILE_FIELDS):
        return None
    key, path, sha256, map_id = data["key"], data["path"], data["sha256"], data["map_id"]
    frames, owned = data["frame_count"], data.get("owned_count")
    extent = data["extent"]
    if not (type(key) is str and type(path) is str and type(sha256) is str
            and type(map_id) is str and type(frames) is int and frames >= 0
            and (not enu or (type(owned) is int and 0 <= owned <= frames))
            and type(extent) is dict and len(extent) == 4
            and (_ENU_KEY if enu else _KEY).match(key) and check_member_name(path) is None):
        return None
    values: tuple[Any, ...] = tuple(extent.get(name) for name in _EXTENT_FIELDS)
    if not all(type(v) in (float, int) and math.isfinite(v) for v in values):
        return None
    return Tile(key=key, path=path, sha256=sha256, map_id=map_id, frame_count=frames,
                extent=tuple(float(v) for v in values),  # type: ignore[arg-type]
                owned_count=owned)


@dataclass(frozen=True, kw_only=True)
class TileSet:
    tileset_id: str
    grid: Grid
    tiles: tuple[Tile, ...]
    format_version: str = "1.0"

    @property
    def zoom(self) -> int:
        if not isinstance(self.grid, MercatorGrid):
            raise AttributeError("an ENU tile set has no zoom")  # noqa: TRY004 (a property)
        return self.grid.zoom

    def to_dict(self) -> dict[str, Any]:
        return {"format": TILESET_FORMAT, "format_version": self.format_version,
                "tileset_id": self.tileset_id, "grid": self.grid.to_dict(),
                "tiles": [t.to_dict() for t in self.tiles]}

    @classmethod
    def from_dict(cls, data: Any) -> TileSet:
        f = Fields(data, "tileset", "TILE-1")
        if f.str("format") != TILESET_FORMAT:
            raise f.error("format", f"expected {TILESET_FORMAT!r}")
        version = f.str("format_version")
        major, minor = parse_version(version)
        if major != 1:
            raise FormatError(f"tile-set version {version} is not supported", requirement="VER-1",
                              location="tileset.format_version")
        grid_fields = Fields(f.object("grid"), "tileset.grid", "TILE-1", strict=minor <= 1)
        scheme = grid_fields.str("scheme", choices=("web-mercator-xyz", "enu"))
        grid: Grid
        if scheme == "enu":
            if minor < 1:
                raise grid_fields.error("scheme", "ENU tile grids need tile-set version 1.1")
            grid = EnuGrid(size_m=grid_fields.float("size_m"),
                           halo_m=grid_fields.float("halo_m"),
                           datum=Datum.from_dict(grid_fields.object("datum")))
        else:
            grid = MercatorGrid(zoom=grid_fields.int("zoom", minimum=0, maximum=30))
        grid_fields.done()
        tiles = tuple(Tile.from_dict(t, i, grid) for i, t in enumerate(f.list("tiles")))
        for what in ("key", "path"):  # one tile a key, one file a tile
            counts = collections.Counter(getattr(t, what) for t in tiles)
            repeated = sorted(v for v, n in counts.items() if n > 1)
            if repeated:
                raise f.error("tiles", f"duplicate tile {what}(s) {brief(repeated)}")
        tileset = cls(tileset_id=f.str("tileset_id"), grid=grid, tiles=tiles,
                      format_version=version)
        f.done()
        return tileset

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> TileSet:
        """Parse a manifest file or URL (``http(s)://``, ``s3://``, ``gs://``, ``az://``); a
        :class:`FormatError` naming it when it is not one (a
        :class:`~sfmap_format.remote.RemoteError` when it cannot be fetched)."""
        from .remote import fetch_bytes, is_url

        try:
            data = fetch_bytes(str(path)) if is_url(path) else _read_manifest(Path(path))
            return cls.from_dict(_parse_manifest(data))
        except OSError as exc:
            if isinstance(exc, SfmapError):
                raise
            raise FormatError(f"cannot read tile-set manifest: {exc}", requirement="TILE-1",
                              path=str(path)) from None
        except FormatError as exc:
            exc.path = str(path)
            raise

    def tile(self, key: str) -> Tile | None:
        return self._by_key.get(key)

    @functools.cached_property
    def _by_key(self) -> dict[str, Tile]:
        """Tiles by key (the first of a duplicated key, which validation reports)."""
        by_key: dict[str, Tile] = {}
        for tile in self.tiles:
            by_key.setdefault(tile.key, tile)
        return by_key

    def tiles_near(self, lat: float, lon: float) -> list[Tile]:
        """The tile containing ``(lat, lon)`` and its 8 neighbours, where present."""
        if isinstance(self.grid, EnuGrid):
            e, n, _ = geodetic2enu(lat, lon, self.grid.datum.origin_height_m,
                                   *self.grid.datum.origin, crs=self.grid.datum.crs)
            (x, y), = self.grid.owner_indices(np.array([[e, n]])).tolist()
        else:
            _, x, y = (int(v) for v in tile_key(lat, lon, self.grid.zoom).split("/"))
        keys = [self._key(x + dx, y + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
        return [self._by_key[k] for k in keys if k in self._by_key]

    def _key(self, x: int, y: int) -> str:
        if isinstance(self.grid, EnuGrid):
            return self.grid.key(x, y)
        return f"{self.grid.zoom}/{x}/{y}"


class TileFiles:
    """Where the files of a tile set are: beside a local manifest, or, for a manifest URL,
    downloaded into a verified local cache (:class:`~sfmap_format.remote.RemoteTiles`)."""

    def __init__(self, manifest: str | os.PathLike[str], cache_dir: Path | None = None) -> None:
        from .remote import RemoteTiles, default_cache_dir, is_url

        self.manifest = str(manifest)
        self.remote = RemoteTiles(self.manifest, cache_dir or default_cache_dir()) \
            if is_url(manifest) else None
        self._folder = os.path.dirname(self.manifest) or "."
        self._real_folder = os.path.realpath(self._folder)

    def path(self, tile: Tile) -> Path:
        """A local path of the tile's file (fetched first when remote); refuses a path that
        leaves the manifest's folder, by name or through a link, and anything but a regular
        file (a FIFO or device would block or never end) (TILE-2)."""
        reason = check_member_name(tile.path)
        if reason:
            raise FormatError(f"tile {tile.key} path {brief(tile.path)} {reason}",
                              requirement="TILE-2", path=self.manifest)
        if self.remote is not None:
            return self.remote.local_path(tile.path, tile.sha256)
        where = self._where(tile.path)
        if where == "outside":
            raise FormatError(f"tile {tile.key} path {brief(tile.path)} leads outside the "
                              "tile set's folder (through a link)", requirement="TILE-2",
                              path=self.manifest)
        if where == "other":
            raise FormatError(f"tile {tile.key} path {brief(tile.path)} is not a regular file",
                              requirement="TILE-2", path=self.manifest)
        return Path(self._folder, tile.path)

    def _where(self, relative: str) -> str:
        """``"file"``, ``"missing"``, ``"other"`` (not a regular file) or ``"outside"`` (a
        link leads out of the folder) for a safe relative path: its own components are
        looked at one by one (a set holds up to 10^5 tiles; resolving the whole path each
        time would cost a system call per folder above it)."""
        current = self._real_folder
        info = None
        for part in relative.split("/"):
            current = os.path.join(current, part)
            try:
                info = os.lstat(current)
            except OSError:
                return "missing"
            if stat.S_ISLNK(info.st_mode):
                current = os.path.realpath(current)
                if not current.startswith(os.path.join(self._real_folder, "")):
                    return "outside"
                try:
                    info = os.stat(current)
                except OSError:
                    return "missing"
        return "file" if info is not None and stat.S_ISREG(info.st_mode) else "other"

    def open(self, tile: Tile, *, lazy: bool = True) -> SfMap:
        """The tile's map, checked against its manifest entry (TILE-4: map id, frame count,
        owned frames), so that no tool indexes past the frames a file really has."""
        sfmap = open_map(self.path(tile), lazy=lazy)
        problem = None
        if sfmap.map_id != tile.map_id:
            problem = f"file is map {sfmap.map_id}, the manifest says {tile.map_id}"
        elif len(sfmap) != tile.frame_count:
            problem = f"file has {len(sfmap)} frames, the manifest says {tile.frame_count}"
        if problem:
            sfmap.close()
            raise FormatError(f"tile {tile.key}: {problem} (the tile set was changed; "
                              "validate it)", requirement="TILE-4", path=self.manifest)
        return sfmap

    @property
    def bytes_downloaded(self) -> int:
        return 0 if self.remote is None else self.remote.bytes_downloaded


def _read_manifest(path: Path) -> bytes:
    """A local manifest's bytes: a regular file (a FIFO would block), at most the size a
    remote one may have."""
    from .remote import MAX_MANIFEST_BYTES

    if path.exists() and not path.is_file():
        raise FormatError("tile-set manifest is not a regular file", requirement="TILE-1",
                          path=str(path))
    with open(path, "rb") as handle:
        data = handle.read(MAX_MANIFEST_BYTES + 1)
    if len(data) > MAX_MANIFEST_BYTES:
        raise FormatError(f"tile-set manifest is larger than {MAX_MANIFEST_BYTES} bytes",
                          requirement="TILE-1", path=str(path))
    return data


def _parse_manifest(data: bytes) -> Any:
    """Manifest bytes as JSON; a FormatError for bytes that are not (too deep included)."""
    try:
        return json.loads(data.decode("utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
        raise FormatError(f"tile-set manifest is not UTF-8 JSON: {reason}",
                          requirement="TILE-1", location="tileset") from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def is_tileset_path(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` (a file or URL) names a tile-set manifest rather than a map file: map
    files are HDF5 or zip, manifests JSON (``*.sfmap-tiles.json`` by convention)."""
    return str(path).lower().endswith(".json")


def validate_tileset(path: str | os.PathLike[str],
                     progress: Callable[[int, int], None] | None = None) -> ValidationReport:
    """Check a tile-set manifest and every tile it lists (spec TILE-1..9);
    ``progress(done, total)`` is called as tiles are checked."""
    path = Path(path)
    report = ValidationReport(path=str(path), encoding="tileset")
    try:
        raw = _parse_manifest(_read_manifest(path))
    except OSError as exc:
        report.readable = False
        report.error("TILE-1", "tileset", f"cannot read tile-set manifest: {exc}")
        return report
    except FormatError as exc:
        report.readable = False
        report.from_exception(exc, "tileset")
        return report
    try:
        tileset = TileSet.from_dict(raw)
    except FormatError as exc:
        report.from_exception(exc, "tileset")
        return report
    report.format_version = tileset.format_version
    files = TileFiles(path)
    owned: dict[str, dict[str, NDArray[np.float64]]] = {}
    halos: dict[str, tuple[list[str], NDArray[np.float64]]] = {}
    for done, tile in enumerate(tileset.tiles, 1):
        if progress is not None and (done % 256 == 0 or done == len(tileset.tiles)):
            progress(done, len(tileset.tiles))
        where = f"tiles[{tile.key}]"
        if isinstance(tileset.grid, MercatorGrid) and int(tile.key.split("/")[0]) != tileset.zoom:
            report.error("TILE-1", f"{where}.key",
                         f"key zoom differs from grid zoom {tileset.zoom}")
        try:
            tile_path = files.path(tile)
        except FormatError as exc:
            report.from_exception(exc, f"{where}.path")
            continue
        if not tile_path.is_file():
            report.error("TILE-3", f"{where}.path", f"tile file {tile.path} does not exist")
            continue
        if file_sha256(tile_path) != tile.sha256:
            report.error("TILE-3", f"{where}.sha256", "tile file checksum does not match")
        try:
            with open_map(tile_path) as tile_map:
                positions = _check_tile_content(tile, tile_map, where, report)
                if isinstance(tileset.grid, EnuGrid) and positions is not None:
                    ids = tile_map.frames.frame_id.astype(str).tolist()
                    owned_count = tile.owned_count or 0
                    _check_enu_tile(tileset.grid, tile, tile_map, positions, where, report)
                    owned[tile.key] = dict(zip(ids[:owned_count], positions[:owned_count]))
                    halos[tile.key] = (ids[owned_count:], positions[owned_count:])
        except SfmapError as exc:
            report.error("TILE-3", where, f"tile is not a readable map: {exc}")
    if isinstance(tileset.grid, EnuGrid):
        _check_ownership(tileset.grid, owned, halos, report)
    return report


def _check_tile_content(tile: Tile, tile_map: SfMap, where: str, report: ValidationReport
                        ) -> NDArray[np.float64] | None:
    """TILE-4 and the Web-Mercator TILE-5; the frames' ENU positions for the ENU checks."""
    if tile_map.map_id != tile.map_id:
        report.error("TILE-4", f"{where}.map_id", "map id differs from the tile's file")
    if len(tile_map) != tile.frame_count:
        report.error("TILE-4", f"{where}.frame_count",
                     f"tile lists {tile.frame_count} frames, the file has {len(tile_map)}")
        return None  # its owned count cannot be checked against the frames either
    if not tile_map.datum.is_geodetic:
        report.error("TILE-4", where, "tiles must be geo-referenced (datum kind 'local')")
        return None
    positions = np.asarray(tile_map.frames.t_world_cam, np.float64)
    if len(tile_map) == 0:
        return positions
    lat, lon, _ = enu2geodetic(positions, *tile_map.datum.origin, crs=tile_map.datum.crs)
    actual = (float(lat.min()), float(lon.min()), float(lat.max()), float(lon.max()))
    if not np.allclose(actual, tile.extent, atol=1e-7):
        report.error("TILE-4", f"{where}.extent", f"extent {tile.extent} differs from the "
                     f"frames' extent {tuple(round(v, 7) for v in actual)}")
    if tile.owned_count is not None:
        return positions
    bounds = tile_bounds(tile.key)
    tol = _EDGE_TOLERANCE_DEG
    outside = ((lat < bounds[0] - tol) | (lat > bounds[2] + tol)
               | (lon < bounds[1] - tol) | (lon > bounds[3] + tol))
    if outside.any():
        report.error("TILE-5", where, f"{int(outside.sum())} frame(s) lie outside tile "
                     f"{tile.key}'s bounds")
    return positions


def _check_enu_tile(grid: EnuGrid, tile: Tile, tile_map: SfMap, positions: NDArray[np.float64],
                    where: str, report: ValidationReport) -> None:
    """TILE-7 (the set's datum) and TILE-8 (owned frames first, inside; halo frames after)."""
    if tile_map.datum != grid.datum:
        report.error("TILE-7", f"{where}.datum", "tile datum differs from the tile set's; "
                     "every tile of an ENU tile set is in the set's datum")
        return
    if len(positions) == 0:
        return
    owned_count = tile.owned_count or 0
    i, j = grid.indices(tile.key)
    owners = grid.owner_indices(positions)
    mine = (owners[:, 0] == i) & (owners[:, 1] == j)
    if not mine[:owned_count].all():
        report.error("TILE-8", where, f"{int((~mine[:owned_count]).sum())} of the first "
                     f"{owned_count} (owned) frames lie outside tile {tile.key}'s square")
    if mine[owned_count:].any():
        report.error("TILE-8", where, f"{int(mine[owned_count:].sum())} halo frame(s) lie "
                     f"inside tile {tile.key}'s own square: they must come first, as owned")
    reach = grid.in_halo(tile.key, positions[owned_count:])
    if not reach.all():
        report.error("TILE-8", where, f"{int((~reach).sum())} halo frame(s) lie farther than "
                     f"halo_m = {grid.halo_m} m from tile {tile.key}'s square")


def _check_ownership(grid: EnuGrid, owned: dict[str, dict[str, NDArray[np.float64]]],
                     halos: dict[str, tuple[list[str], NDArray[np.float64]]],
                     report: ValidationReport) -> None:
    """TILE-9: each frame owned once; each halo frame a copy of its owner's frame."""
    seen: dict[str, str] = {}
    for key, frames in owned.items():
        for frame_id in frames:
            if frame_id in seen:
                report.error("TILE-9", f"tiles[{key}]", f"frame {frame_id!r} is owned by tiles "
                             f"{seen[frame_id]} and {key}")
            seen.setdefault(frame_id, key)
    for key, (ids, positions) in halos.items():
        owners = grid.owner_indices(positions) if len(ids) else np.zeros((0, 2), np.int64)
        for frame_id, position, (i, j) in zip(ids, positions, owners.tolist()):
            owner = grid.key(i, j)
            if owner not in owned:
                continue  # the owner tile is not listed or failed its own checks
            original = owned[owner].get(frame_id)
            if original is None or not np.allclose(original, position, atol=1e-6):
                report.error("TILE-9", f"tiles[{key}]", f"halo frame {frame_id!r} is not "
                             f"the frame tile {owner} owns")
                break


def index_tiles(map_paths: list[Path], zoom: int, output: str | os.PathLike[str],
                tileset_id: str | None = None, overwrite: bool = False) -> TileSet:
    """Write a tile-set manifest for existing map files, one tile each (paths made relative).

    Every frame of a file must fall in the same ``zoom`` tile; splitting maps into tiles is a
    separate tool. The manifest is written atomically.
    """
    import uuid

    from .writer import write_atomically

    output = Path(output)
    tiles = []
    for map_path in map_paths:
        with open_map(map_path) as tile_map:
            if not tile_map.datum.is_geodetic or len(tile_map) == 0:
                raise FormatError("tiles need a geo-referenced map with frames",
                                  requirement="TILE-4", path=str(map_path))
            lat, lon, _ = enu2geodetic(tile_map.frames.t_world_cam, *tile_map.datum.origin,
                                       crs=tile_map.datum.crs)
            keys = {tile_key(a, o, zoom) for a, o in zip(lat.tolist(), lon.tolist())}
            if len(keys) != 1:
                raise FormatError(f"frames span {len(keys)} tiles at zoom {zoom}",
                                  requirement="TILE-5", path=str(map_path))
            tiles.append(Tile(key=keys.pop(), path=os.path.relpath(map_path, output.parent),
                              sha256=file_sha256(Path(map_path)), map_id=tile_map.map_id,
                              frame_count=len(tile_map),
                              extent=(float(lat.min()), float(lon.min()), float(lat.max()),
                                      float(lon.max()))))
    tileset = TileSet(tileset_id=tileset_id or str(uuid.uuid4()), grid=MercatorGrid(zoom),
                      tiles=tuple(tiles))
    write_atomically(output, (json.dumps(tileset.to_dict(), indent=2) + "\n").encode("utf-8"),
                     overwrite)
    return tileset
