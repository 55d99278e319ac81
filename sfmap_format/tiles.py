"""Tile sets: one logical map spread over many map files on a Web-Mercator XYZ grid.

A tile-set manifest (``*.sfmap-tiles.json``, spec TILE) lists map files keyed by ``z/x/y`` slippy
tile keys (EPSG:3857 tiling, the OpenStreetMap convention: x east from -180 deg, y south from
+85.0511 deg, ``2**z`` tiles a side). Each entry gives the file's relative path, its SHA-256, its
map id, its frame count and the lat/lon extent of its frames. A localizer picks the tiles near a
position with :func:`tile_key` and loads only those.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._json import Fields
from ._zip import check_member_name
from .errors import FormatError, SfmapError
from .geodesy import enu2geodetic
from .manifest import parse_version
from .validate import ValidationReport

__all__ = [
    "TILESET_FORMAT",
    "Tile",
    "TileSet",
    "file_sha256",
    "index_tiles",
    "tile_bounds",
    "tile_key",
    "validate_tileset",
]

TILESET_FORMAT = "sfmap-tileset"
_KEY = re.compile(r"^(\d{1,2})/(\d+)/(\d+)$")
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


@dataclass(frozen=True, kw_only=True)
class Tile:
    key: str
    path: str
    sha256: str
    map_id: str
    frame_count: int
    extent: tuple[float, float, float, float]  # min_lat, min_lon, max_lat, max_lon

    def to_dict(self) -> dict[str, Any]:
        return {"key": self.key, "path": self.path, "sha256": self.sha256, "map_id": self.map_id,
                "frame_count": self.frame_count,
                "extent": dict(zip(("min_lat", "min_lon", "max_lat", "max_lon"), self.extent))}

    @classmethod
    def from_dict(cls, data: Any, index: int) -> Tile:
        f = Fields(data, f"tiles[{index}]", "TILE-1")
        extent = Fields(f.object("extent"), f"tiles[{index}].extent", "TILE-1")
        tile = cls(key=f.str("key"), path=f.str("path"), sha256=f.str("sha256"),
                   map_id=f.str("map_id"), frame_count=f.int("frame_count", minimum=0),
                   extent=(extent.float("min_lat"), extent.float("min_lon"),
                           extent.float("max_lat"), extent.float("max_lon")))
        extent.done()
        f.done()
        if not _KEY.match(tile.key):
            raise f.error("key", f"tile key {tile.key!r} is not z/x/y")
        return tile


@dataclass(frozen=True, kw_only=True)
class TileSet:
    tileset_id: str
    zoom: int
    tiles: tuple[Tile, ...]
    format_version: str = "1.0"

    def to_dict(self) -> dict[str, Any]:
        return {"format": TILESET_FORMAT, "format_version": self.format_version,
                "tileset_id": self.tileset_id,
                "grid": {"scheme": "web-mercator-xyz", "zoom": self.zoom},
                "tiles": [t.to_dict() for t in self.tiles]}

    @classmethod
    def from_dict(cls, data: Any) -> TileSet:
        f = Fields(data, "tileset", "TILE-1")
        if f.str("format") != TILESET_FORMAT:
            raise f.error("format", f"expected {TILESET_FORMAT!r}")
        version = f.str("format_version")
        if parse_version(version)[0] != 1:
            raise FormatError(f"tile-set version {version} is not supported", requirement="VER-1",
                              location="tileset.format_version")
        grid = Fields(f.object("grid"), "tileset.grid", "TILE-1")
        grid.str("scheme", choices=("web-mercator-xyz",))
        zoom = grid.int("zoom", minimum=0)
        grid.done()
        tiles = tuple(Tile.from_dict(t, i) for i, t in enumerate(f.list("tiles")))
        tileset = cls(tileset_id=f.str("tileset_id"), zoom=zoom, tiles=tiles,
                      format_version=version)
        f.done()
        return tileset

    def tiles_near(self, lat: float, lon: float) -> list[Tile]:
        """The tile containing ``(lat, lon)`` and its 8 neighbours, where present."""
        _, x, y = (int(v) for v in tile_key(lat, lon, self.zoom).split("/"))
        keys = {f"{self.zoom}/{x + dx}/{y + dy}" for dx in (-1, 0, 1) for dy in (-1, 0, 1)}
        return [t for t in self.tiles if t.key in keys]


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


def validate_tileset(path: str | os.PathLike[str]) -> ValidationReport:
    """Check a tile-set manifest and every tile it lists (spec TILE-1..5)."""
    from .reader import open_map

    path = Path(path)
    report = ValidationReport(path=str(path), encoding="tileset")
    try:
        tileset = TileSet.from_dict(json.loads(path.read_text("utf-8")))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        report.readable = False
        report.error("TILE-1", "tileset", f"cannot read tile-set manifest: {exc}")
        return report
    except FormatError as exc:
        report.from_exception(exc, "tileset")
        return report
    report.format_version = tileset.format_version
    keys = [t.key for t in tileset.tiles]
    for key in sorted({k for k in keys if keys.count(k) > 1}):
        report.error("TILE-1", f"tiles[{key}]", "duplicate tile key")
    for tile in tileset.tiles:
        where = f"tiles[{tile.key}]"
        if int(tile.key.split("/")[0]) != tileset.zoom:
            report.error("TILE-1", f"{where}.key", f"key zoom differs from grid zoom {tileset.zoom}")
        reason = check_member_name(tile.path)
        if reason:
            report.error("TILE-2", f"{where}.path", f"tile path {tile.path!r} {reason}")
            continue
        tile_path = path.parent / tile.path
        if not tile_path.is_file():
            report.error("TILE-3", f"{where}.path", f"tile file {tile.path} does not exist")
            continue
        if file_sha256(tile_path) != tile.sha256:
            report.error("TILE-3", f"{where}.sha256", "tile file checksum does not match")
        try:
            with open_map(tile_path) as tile_map:
                _check_tile_content(tile, tile_map, where, report)
        except SfmapError as exc:
            report.error("TILE-3", where, f"tile is not a readable map: {exc}")
    return report


def _check_tile_content(tile: Tile, tile_map: Any, where: str, report: ValidationReport) -> None:
    if tile_map.map_id != tile.map_id:
        report.error("TILE-4", f"{where}.map_id", "map id differs from the tile's file")
    if len(tile_map) != tile.frame_count:
        report.error("TILE-4", f"{where}.frame_count",
                     f"tile lists {tile.frame_count} frames, the file has {len(tile_map)}")
    if not tile_map.datum.is_geodetic:
        report.error("TILE-4", where, "tiles must be geo-referenced (datum kind 'local')")
        return
    if len(tile_map) == 0:
        return
    lat, lon, _ = enu2geodetic(tile_map.frames.t_world_cam, *tile_map.datum.origin,
                               crs=tile_map.datum.crs)
    actual = (float(lat.min()), float(lon.min()), float(lat.max()), float(lon.max()))
    if not np.allclose(actual, tile.extent, atol=1e-7):
        report.error("TILE-4", f"{where}.extent", f"extent {tile.extent} differs from the "
                     f"frames' extent {tuple(round(v, 7) for v in actual)}")
    bounds = tile_bounds(tile.key)
    tol = _EDGE_TOLERANCE_DEG
    outside = ((lat < bounds[0] - tol) | (lat > bounds[2] + tol)
               | (lon < bounds[1] - tol) | (lon > bounds[3] + tol))
    if outside.any():
        report.error("TILE-5", where, f"{int(outside.sum())} frame(s) lie outside tile "
                     f"{tile.key}'s bounds")


def index_tiles(map_paths: list[Path], zoom: int, output: str | os.PathLike[str],
                tileset_id: str | None = None, overwrite: bool = False) -> TileSet:
    """Write a tile-set manifest for existing map files, one tile each (paths made relative).

    Every frame of a file must fall in the same ``zoom`` tile; splitting maps into tiles is a
    separate tool. The manifest is written atomically.
    """
    import uuid

    from .reader import open_map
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
    tileset = TileSet(tileset_id=tileset_id or str(uuid.uuid4()), zoom=zoom, tiles=tuple(tiles))
    write_atomically(output, (json.dumps(tileset.to_dict(), indent=2) + "\n").encode("utf-8"),
                     overwrite)
    return tileset
