"""Frame queries on a map: by place, view direction, session, time, score, image and redaction.

:func:`query` returns the frames that pass every filter given (AND), ordered by distance to
the query point when there is one, else by image similarity when there is an image, else in
file order, each with the distance and similarity that matched. :func:`subset` writes the
matching frames as a new, valid map (blobs byte-identical, descriptor sets kept, sessions
reduced to those present, a provenance entry naming the filter).

Positions: ``near`` / ``bbox`` are geodetic (WGS 84 degrees, heights in the datum's CRS) and
need a geo-referenced map; ``near_enu`` / ``bbox_enu`` are in the map's own world frame and
work for every map. A query point without a height measures horizontal distance. Headings
are compass degrees (0 north, 90 east) of the camera's viewing direction.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfmap_format import MapWriter, ProvenanceEntry, SfMap, __version__, open_map
from sfmap_format.convert import copy_frames, refuse_same_file, writer_like
from sfmap_format.geodesy import enu2geodetic, geodetic2enu
from sfmap_format.pose import quat_wxyz_to_matrix
from sfmap_format.tiles import EnuGrid, Tile, TileFiles, TileSet
from sfmap_format.writer import now_utc

from ..common.errors import ToolUsageError
from ..common.provenance import derived_from
from ..common.timeconv import utc_to_system_ns

__all__ = ["FrameQuery", "QueryError", "QueryResult", "ScoreFilter", "SubsetSummary", "TileHit",
           "headings_deg", "parse_score", "parse_time", "query", "query_tileset", "subset",
           "subset_tileset"]

_SCORE = re.compile(r"^([a-z][a-z0-9_]*)\s*(<=|>=|==|=|<|>)\s*(.+)$")
_COMPARE: dict[str, Callable[[NDArray[np.float64], float], NDArray[np.bool_]]] = {
    "<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal,
    "=": np.equal, "==": np.equal}


class QueryError(ToolUsageError):
    """A filter that cannot be applied to this map (unknown session or score, a geodetic
    filter on a local map, ...); the message says which and what to use instead."""


@dataclass(frozen=True)
class ScoreFilter:
    """``name op value``, e.g. ``freshness >= 2``; frames without the score never pass."""

    name: str
    op: str
    value: float

    def __str__(self) -> str:
        return f"{self.name}{self.op}{self.value:g}"


@dataclass(frozen=True)
class FrameQuery:
    """Filters, all optional, combined with AND (see the module docstring)."""

    near: tuple[float, ...] | None = None          # lat, lon[, height]
    near_enu: tuple[float, ...] | None = None      # x, y[, z] in the world frame
    radius_m: float | None = None
    bbox: tuple[float, float, float, float] | None = None      # west, south, east, north
    bbox_enu: tuple[float, float, float, float] | None = None  # x min, y min, x max, y max
    heading_deg: float | None = None
    gate_deg: float = 45.0
    sessions: tuple[str, ...] = ()
    since_ns: int | None = None                     # as stored, in the frames' time system
    until_ns: int | None = None
    since_utc: datetime | None = None               # calendar times, converted per frame
    until_utc: datetime | None = None
    scores: tuple[ScoreFilter, ...] = ()
    image: NDArray[np.uint8] | None = None         # RGB or grey query image
    top: int = 10                                   # frames kept by image similarity
    descriptor_set: str | None = None
    limit: int | None = None
    #: True: frames examined for every redaction class the map records; False: the others.
    redacted: bool | None = None

    def describe(self) -> dict[str, Any]:
        """The filter as plain values (provenance, JSON), without the image's pixels."""
        out = {k: v.isoformat() if isinstance(v, datetime) else v
               for k, v in asdict(self).items()
               if k not in ("image", "scores") and v not in (None, ())}
        if self.scores:
            out["scores"] = [str(s) for s in self.scores]
        if self.image is not None:
            out["image"] = f"{self.image.shape[1]}x{self.image.shape[0]}"
        else:
            out.pop("top", None)
        return out


@dataclass(frozen=True)
class QueryResult:
    """Matching frames (indices into the map, in result order) and what they matched by."""

    indices: NDArray[np.intp]
    distance_m: NDArray[np.float64] | None = None
    similarity: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return len(self.indices)


def headings_deg(T_world_cam: NDArray[np.float64]) -> NDArray[np.float64]:
    """Compass heading (0 north, 90 east) of each camera's viewing direction, (N, 4, 4)."""
    return _compass(T_world_cam[:, :3, 2])


def _compass(axes: NDArray[np.float64]) -> NDArray[np.float64]:
    return (np.degrees(np.arctan2(axes[:, 0], axes[:, 1])) + 360.0) % 360.0


def parse_score(text: str) -> ScoreFilter:
    """``freshness>=2`` as a :class:`ScoreFilter`; :class:`QueryError` if malformed."""
    found = _SCORE.match(text.strip())
    if not found:
        raise QueryError(f"score filter {text!r} is not NAME<VALUE, NAME>=VALUE, ... "
                         "(e.g. freshness>1)")
    name, op, value = found.groups()
    try:
        number = float(value)
    except ValueError:
        raise QueryError(f"score filter {text!r}: {value!r} is not a number") from None
    if not np.isfinite(number):
        raise QueryError(f"score filter {text!r}: the value must be finite")
    return ScoreFilter(name, op, number)


def parse_time(text: str) -> int | datetime:
    """Nanoseconds as stored (an integer) or an ISO 8601 calendar time (UTC unless it has an
    offset), which is converted to each frame's time system when compared."""
    text = text.strip()
    if re.fullmatch(r"[+-]?\d+", text):
        return int(text)
    try:
        moment = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise QueryError(f"time {text!r} is neither nanoseconds nor ISO 8601 "
                         "(2026-06-01T08:00:00Z)") from None
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def _geodetic(sfmap: SfMap, what: str) -> None:
    if not sfmap.datum.is_geodetic:
        raise QueryError(f"{sfmap.path}: the map is local (not geo-referenced); {what} needs "
                         "latitude and longitude: use the -enu form in the map's own frame, "
                         "or geo-reference the map first (sfmap georef)")


def _point(sfmap: SfMap, q: FrameQuery) -> NDArray[np.float64] | None:
    """The query point in the world frame (NaN height: horizontal distance), or None."""
    if q.near is not None and q.near_enu is not None:
        raise QueryError("give either near (lat, lon) or near_enu (x, y), not both")
    if q.near is not None:
        _geodetic(sfmap, "near")
        if len(q.near) not in (2, 3):
            raise QueryError("near is LAT,LON or LAT,LON,HEIGHT")
        lat, lon = q.near[:2]
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise QueryError(f"near {lat}, {lon} is not a latitude and longitude in degrees")
        height = q.near[2] if len(q.near) == 3 else sfmap.datum.origin_height_m
        enu = geodetic2enu(lat, lon, height, *sfmap.datum.origin, crs=sfmap.datum.crs)
        point = np.asarray(enu, np.float64).reshape(3)
        return point if len(q.near) == 3 else np.array([point[0], point[1], np.nan])
    if q.near_enu is not None:
        if len(q.near_enu) not in (2, 3):
            raise QueryError("near_enu is X,Y or X,Y,Z")
        return np.array([*q.near_enu[:2], q.near_enu[2] if len(q.near_enu) == 3 else np.nan],
                        np.float64)
    return None


def _bbox_degrees(q: FrameQuery) -> tuple[float, float, float, float] | None:
    if q.bbox is None:
        return None
    west, south, east, north = q.bbox
    if not (-90 <= south <= north <= 90 and -180 <= west <= 180 and -180 <= east <= 180):
        raise QueryError(f"bbox {q.bbox} is not WEST,SOUTH,EAST,NORTH in degrees "
                         "(south <= north)")
    return q.bbox


def _bbox_enu(q: FrameQuery) -> tuple[float, float, float, float] | None:
    if q.bbox_enu is not None and not (q.bbox_enu[0] <= q.bbox_enu[2]
                                       and q.bbox_enu[1] <= q.bbox_enu[3]):
        raise QueryError(f"bbox_enu {q.bbox_enu} is not XMIN,YMIN,XMAX,YMAX")
    return q.bbox_enu


def _in_bbox(sfmap: SfMap, q: FrameQuery, centres: NDArray[np.float64]) -> NDArray[np.bool_]:
    keep = np.ones(len(centres), bool)
    degrees = _bbox_degrees(q)
    if degrees is not None:
        _geodetic(sfmap, "bbox")
        west, south, east, north = degrees
        lat, lon, _ = enu2geodetic(centres, *sfmap.datum.origin, crs=sfmap.datum.crs)
        across = (lon >= west) & (lon <= east) if west <= east else (lon >= west) | (lon <= east)
        keep &= across & (lat >= south) & (lat <= north)  # west > east: across 180 degrees
    enu = _bbox_enu(q)
    if enu is not None:
        x0, y0, x1, y1 = enu
        keep &= (centres[:, 0] >= x0) & (centres[:, 0] <= x1) \
            & (centres[:, 1] >= y0) & (centres[:, 1] <= y1)
    return keep


Box = tuple[NDArray[np.float64], NDArray[np.float64]]


def _search_boxes(sfmap: SfMap, q: FrameQuery, point: NDArray[np.float64] | None
                  ) -> list[Box] | None:
    """World-frame boxes that hold every frame the spatial filters can keep (their union),
    for the stored index; None without a spatial filter."""
    constraints: list[list[Box]] = []
    if point is not None and q.radius_m is not None:
        reach = np.array([q.radius_m, q.radius_m, np.inf if np.isnan(point[2])
                          else q.radius_m])
        centre = np.nan_to_num(point, nan=0.0)
        constraints.append([(centre - reach, centre + reach)])
    enu = _bbox_enu(q)
    if enu is not None:
        constraints.append([(np.array([enu[0], enu[1], -np.inf]),
                             np.array([enu[2], enu[3], np.inf]))])
    degrees = _bbox_degrees(q)
    index = sfmap.spatial_index
    if degrees is not None and index is not None and len(index.blocks):
        _geodetic(sfmap, "bbox")
        west, south, east, north = degrees
        spans = [(west, east)] if west <= east else [(west, 180.0), (-180.0, east)]
        constraints.append([_geodetic_box(sfmap, south, north, a, b) for a, b in spans])
    if not constraints:
        return None
    boxes = constraints[0]
    for options in constraints[1:]:
        boxes = [(np.maximum(a[0], b[0]), np.minimum(a[1], b[1])) for a in boxes
                 for b in options]
    return boxes


def _geodetic_box(sfmap: SfMap, south: float, north: float, west: float, east: float,
                  samples: int = 64) -> Box:
    """A world-frame box around the part of the map inside a latitude-longitude rectangle:
    the rectangle's edges, at the lowest and highest height of the map's frames, in the
    world frame (x and y of a fixed latitude and longitude are linear in height, so the
    extremes lie there), widened by a metre."""
    index = sfmap.spatial_index
    assert index is not None
    low, high = index.blocks[:, :3].min(axis=0), index.blocks[:, 3:].max(axis=0)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        # boxes may be unbounded (INDEX-3): no pruning then; the exact test still applies
        return np.full(3, -np.inf), np.full(3, np.inf)
    corners = np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1])
                        for z in (low[2], high[2])] + [[np.clip(0.0, low[0], high[0]),
                                                         np.clip(0.0, low[1], high[1]),
                                                         low[2]]])
    origin = sfmap.datum.origin
    heights = enu2geodetic(corners, *origin, crs=sfmap.datum.crs)[2]
    t = np.linspace(0.0, 1.0, samples)
    lats = np.concatenate([np.full(samples, south), np.full(samples, north),
                           south + (north - south) * t, south + (north - south) * t])
    lons = np.concatenate([west + (east - west) * t, west + (east - west) * t,
                           np.full(samples, west), np.full(samples, east)])
    points = [np.asarray(geodetic2enu(lats, lons, np.full(len(lats), h), *origin,
                                      crs=sfmap.datum.crs), np.float64).reshape(3, -1).T
              for h in (heights.min() - 1.0, heights.max() + 1.0)]
    edge = np.vstack(points)
    return (np.array([*(edge[:, :2].min(axis=0) - 1.0), -np.inf]),
            np.array([*(edge[:, :2].max(axis=0) + 1.0), np.inf]))


def _candidates(sfmap: SfMap, boxes: list[Box] | None
                ) -> tuple[NDArray[np.intp] | None, NDArray[np.float64] | None]:
    """Frames (ascending) inside the boxes by the stored index and their centres, or
    ``(None, None)`` (every frame) when there is no box or no index."""
    index = sfmap.spatial_index
    if boxes is None or index is None:
        return None, None
    found = [index.within_box(low, high) for low, high in boxes]
    rows, first = np.unique(np.concatenate([f[0] for f in found]), return_index=True)
    return rows, np.concatenate([f[1] for f in found])[first]


Column = Callable[[str], NDArray[Any]]


def _by_time_and_score(sfmap: SfMap, q: FrameQuery, column: Column, count: int
                       ) -> NDArray[np.bool_]:
    keep = np.ones(count, bool)
    if q.sessions:
        known = set(sfmap.sessions)
        unknown = [s for s in q.sessions if s not in known]
        if unknown:
            raise QueryError(f"{sfmap.path}: no session {', '.join(map(repr, unknown))} "
                             f"(the map has: {', '.join(sorted(known))})")
        keep &= np.isin(column("session_id"), list(q.sessions))
    stored = tuple(None if ns is None else _clipped_ns(ns) for ns in (q.since_ns, q.until_ns))
    for since, until in (stored,
                         (_per_frame(sfmap, column, q.since_utc),
                          _per_frame(sfmap, column, q.until_utc))):
        if since is None and until is None:
            continue
        if since is not None and until is not None and np.any(since > until):
            raise QueryError("since is after until")
        stamps = column("timestamp_ns")
        keep &= (stamps >= (since if since is not None else np.iinfo(np.int64).min)) \
            & (stamps <= (until if until is not None else np.iinfo(np.int64).max))
    if q.redacted is not None:
        record = sfmap.manifest.redaction
        examined = np.ones(count, bool) if record else np.zeros(count, bool)
        for name in record.classes if record else ():
            examined &= column(f"redaction/{name}") >= 0
        keep &= examined if q.redacted else ~examined
    for score in q.scores:
        if score.name not in sfmap.manifest.score_names:
            raise QueryError(f"{sfmap.path}: no score {score.name!r} (the map has: "
                             f"{', '.join(sorted(sfmap.manifest.score_names)) or 'none'})")
        with np.errstate(invalid="ignore"):
            keep &= _COMPARE[score.op](column(f"scores/{score.name}"), score.value)
    return keep


def _per_frame(sfmap: SfMap, column: Column, moment: datetime | None
               ) -> NDArray[np.int64] | None:
    """A calendar time as each frame's timestamp would state it (its time system)."""
    if moment is None:
        return None
    systems = column("time_system")
    out = np.zeros(len(systems), np.int64)
    for system in np.unique(systems):
        if system in ("GPS", "TAI") and moment < _LEAP_TABLE_START:
            out[systems == system] = _INT64.min  # before every timestamp such a map holds
            continue
        try:
            out[systems == system] = _clipped_ns(utc_to_system_ns(moment, str(system)))
        except OverflowError:  # a calendar time datetime cannot shift (year 1, year 9999)
            out[systems == system] = _INT64.min if moment.year < 1970 else _INT64.max
        except ValueError as exc:
            raise QueryError(f"{sfmap.path}: {exc}") from None
    return out


_INT64 = np.iinfo(np.int64)
#: GPS and TAI times are converted with the leap-second table, which starts here; a calendar
#: bound before it lies before every GPS or TAI timestamp a map can hold.
_LEAP_TABLE_START = datetime(1980, 1, 1, tzinfo=UTC)


def _clipped_ns(ns: int) -> int:
    """Nanoseconds clipped to int64: every stored timestamp lies inside (years 1677..2262),
    so a bound beyond it compares the same as the end it is clipped to."""
    return max(min(ns, _INT64.max), _INT64.min)


def query(sfmap: SfMap, q: FrameQuery) -> QueryResult:
    """The frames of ``sfmap`` that pass every filter of ``q`` (see the module docstring);
    :class:`QueryError` for a filter the map cannot answer.

    With a spatial filter and the map's stored index (since 1.3) only the frames of the
    index blocks near the query are read, so a map opened with ``open_map(path, lazy=True)``
    answers without loading its frame table.
    """
    point = _point(sfmap, q)
    if point is not None and (q.radius_m is None or not q.radius_m > 0):
        raise QueryError("a query point needs a positive radius (metres)")
    if point is None and q.radius_m is not None:
        raise QueryError("radius needs a query point (near or near_enu)")
    if q.heading_deg is not None and not 0 <= q.gate_deg <= 180:
        raise QueryError(f"heading gate {q.gate_deg} is not 0..180 degrees")
    if q.image is not None and q.top < 1:
        raise QueryError("top must be at least 1")
    if q.limit is not None and q.limit < 0:
        raise QueryError("limit must not be negative")
    candidates, centres = _candidates(sfmap, _search_boxes(sfmap, q, point))
    columns: dict[str, NDArray[Any]] = {}

    def column(name: str) -> NDArray[Any]:  # the candidates' rows of a column, read once
        if name not in columns:
            columns[name] = sfmap.column(name, candidates)
        return columns[name]

    indices = np.arange(len(sfmap)) if candidates is None else candidates
    if centres is None:
        centres = column("t_world_cam")
    keep = _by_time_and_score(sfmap, q, column, len(indices)) & _in_bbox(sfmap, q, centres)
    if q.heading_deg is not None:
        axes = quat_wxyz_to_matrix(column("q_world_cam"))[:, :, 2]
        offset = (_compass(axes) - q.heading_deg + 180.0) % 360.0 - 180.0
        keep &= np.abs(offset) <= q.gate_deg
    distance = None
    if point is not None:
        dims = 2 if np.isnan(point[2]) else 3
        # one pass over the candidates: cheaper than building a KD-tree for a single query
        distance = np.linalg.norm(centres[:, :dims] - point[:dims], axis=1)
        keep &= distance <= q.radius_m
        distance = distance[keep]
    indices = indices[keep]
    similarity = None
    if q.image is not None:
        from ..describe.retrieve import query_model

        name, model = query_model(sfmap, q.descriptor_set)
        descriptor = model.describe(q.image)
        scores = (_similarities(sfmap.descriptors(name), descriptor)[indices]
                  if candidates is None else
                  (sfmap.descriptor_rows(name, indices).astype(np.float32) @ descriptor
                   ).astype(np.float64))
        best = np.argsort(-scores, kind="stable")[:q.top]
        indices, similarity = indices[best], scores[best]
        distance = None if distance is None else distance[best]
    elif distance is not None:
        nearest = np.argsort(distance, kind="stable")
        indices, distance = indices[nearest], distance[nearest]
    if q.limit is not None:
        indices = indices[:q.limit]
        similarity = None if similarity is None else similarity[:q.limit]
        distance = None if distance is None else distance[:q.limit]
    if candidates is not None:  # a damaged index is an error, not a wrong answer
        sfmap.spatial_index.confirm(indices, centres[np.searchsorted(candidates, indices)],
                                    lambda rows: sfmap.column("t_world_cam", rows))
    return QueryResult(indices=indices, distance_m=distance, similarity=similarity)


def _similarities(matrix: Any, descriptor: NDArray[np.float32], block: int = 65536
                  ) -> NDArray[np.float64]:
    """Every row's dot product with ``descriptor``, read in blocks (memory bounded by one)."""
    out = np.empty(len(matrix))
    for start in range(0, len(matrix), block):
        out[start:start + block] = np.asarray(matrix[start:start + block], np.float32) \
            @ descriptor
    return out


@dataclass
class SubsetSummary:
    """What :func:`subset` wrote."""

    output: str
    frames_in: int = 0
    frames_out: int = 0
    sessions: list[str] = field(default_factory=list)
    bytes_out: int = 0
    seconds: float = 0.0
    filter: dict[str, Any] = field(default_factory=dict)
    #: With a tile set: the tiles the frames came from, and what could not be carried over.
    tiles: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def subset(source: str | os.PathLike[str], output: str | os.PathLike[str], q: FrameQuery, *,
           overwrite: bool = False, progress: Callable[[int], None] | None = None
           ) -> SubsetSummary:
    """Write the frames of ``source`` that ``q`` matches (in file order) as a new map."""
    started = time.perf_counter()
    source, output = Path(source), Path(output)
    refuse_same_file(source, output)
    with open_map(source, lazy=True) as sfmap:
        chosen = np.sort(query(sfmap, q).indices)
        if len(chosen) == 0:
            raise QueryError(f"{source}: no frame matches the filter; nothing to write")
        present = set(sfmap.frames.session_id[chosen].tolist())
        sessions = [s for s in sfmap.manifest.sessions if s.session_id in present]
        summary = SubsetSummary(output=str(output), frames_in=len(sfmap),
                                frames_out=len(chosen),
                                sessions=[s.session_id for s in sessions],
                                filter=q.describe())
        with writer_like(sfmap, output, overwrite=overwrite, keep_identity=False,
                         sessions=sessions) as writer:
            copy_frames(sfmap, writer, chosen.tolist(), progress=progress)
            writer.add_provenance(derived_from(
                "subset", source, sfmap, summary.filter,
                {"frames_in": summary.frames_in, "frames_out": summary.frames_out}))
    summary.bytes_out = output.stat().st_size
    summary.seconds = time.perf_counter() - started
    return summary


def subset_tileset(tileset: str | os.PathLike[str], output: str | os.PathLike[str],
                   q: FrameQuery, *, overwrite: bool = False,
                   progress: Callable[[int], None] | None = None) -> SubsetSummary:
    """Write the frames of a tile set that ``q`` matches as one map: tiles in manifest order,
    file order within each, poses re-expressed in the datum of the first tile with a match
    (exactly, through ECEF). Cameras and sessions are the tiles' (the same id declared
    differently is refused); descriptor sets are kept when every contributing tile has them
    from the same model; tile extensions are not carried over."""
    from ..common.poses import moved_frame, rebased_poses
    from ..curate.merge import shared_descriptor_sets, union_by_id

    started = time.perf_counter()
    tileset, output = Path(tileset), Path(output)
    hits = query_tileset(tileset, q)
    if not hits:
        raise QueryError(f"{tileset}: no frame matches the filter; nothing to write")
    rows: dict[Path, list[int]] = {}
    for hit in hits:
        rows.setdefault(hit.map_path, []).append(hit.index)
    keys = {hit.map_path: hit.tile for hit in hits}
    order = [t.path for t in TileSet.read(tileset).tiles]
    paths = sorted(rows, key=lambda p: order.index(str(p.relative_to(tileset.parent))))
    if any(output.exists() and output.resolve() == p.resolve() for p in paths):
        raise QueryError(f"{output}: the output is one of the tiles; write a new file")
    summary = SubsetSummary(output=str(output), filter=q.describe(),
                            tiles=[keys[p] for p in paths])
    with ExitStack() as stack:
        maps = [stack.enter_context(open_map(p, lazy=True)) for p in paths]
        chosen = [np.sort(np.asarray(rows[p], np.intp)) for p in paths]
        tables = [m.frame_table(c) for m, c in zip(maps, chosen)]
        ids = np.concatenate([t.frame_id for t in tables])
        unique, counts = np.unique(ids, return_counts=True)
        if (counts > 1).any():
            raise QueryError(f"{tileset}: frame id {unique[counts > 1][0]!r} occurs in more "
                             "than one tile; frame ids must be unique across a tile set")
        present = {str(s) for t in tables for s in t.session_id}
        sessions = [s for s in union_by_id(maps, "sessions", "session") if s.session_id in present]
        shared = shared_descriptor_sets(maps, (), summary.warnings)
        if any(m.extensions for m in maps):
            summary.warnings.append("tile extensions are not carried over")
        datum = maps[0].datum
        summary.frames_in = sum(len(m) for m in maps)
        summary.frames_out, summary.sessions = len(ids), [s.session_id for s in sessions]
        with MapWriter(output, datum=datum, cameras=union_by_id(maps, "cameras", "camera"),
                       sessions=sessions, overwrite=overwrite,
                       score_names=sorted({n for m in maps for n in m.manifest.score_names}),
                       pose_covariance=any(m.manifest.has_pose_covariance for m in maps)
                       ) as writer:
            for name in shared:
                writer.add_descriptor_set(maps[0].descriptor_sets[name],
                                          maps[0].descriptor_params(name))
            for sfmap, picked, table in zip(maps, chosen, tables):
                T = rebased_poses(table.T_world_cam, sfmap.datum, datum)
                vectors = {n: sfmap.descriptor_rows(n, picked) for n in shared}
                for k, row in enumerate(picked.tolist()):
                    writer.add_frame(moved_frame(sfmap.frame(row), T[k]),
                                     image=sfmap.image_bytes(row),
                                     depth=sfmap.depth_bytes(row) or None,
                                     depth_sigma=sfmap.depth_sigma_bytes(row) or None,
                                     descriptors={n: v[k] for n, v in vectors.items()})
                    if progress is not None:
                        progress(1)
            writer.add_provenance(ProvenanceEntry(
                operation="subset", time_utc=now_utc(), tool="sfmap subset",
                tool_version=__version__,
                inputs=tuple({"path": str(p), "map_id": m.map_id, "tile": keys[p]}
                             for p, m in zip(paths, maps)),
                parameters={**summary.filter, "tileset": str(tileset)},
                result={"frames_in": summary.frames_in, "frames_out": summary.frames_out}))
    summary.bytes_out = output.stat().st_size
    summary.seconds = time.perf_counter() - started
    return summary


@dataclass(frozen=True)
class TileHit:
    """One matching frame of a tile set: its tile, map file, index there and scores."""

    tile: str
    map_path: Path
    index: int
    distance_m: float | None
    similarity: float | None


def _tile_may_match(tile: Tile, q: FrameQuery) -> bool:
    """Whether a tile's frame extent can hold a frame the spatial filters keep."""
    min_lat, min_lon, max_lat, max_lon = tile.extent
    if q.near is not None and q.radius_m is not None:
        lat, lon = q.near[:2]
        grow_lat = q.radius_m / 111_000.0
        grow_lon = grow_lat / max(np.cos(np.radians(min(abs(lat), 89.9))), 1e-6)
        if not (min_lat - grow_lat <= lat <= max_lat + grow_lat
                and min_lon - grow_lon <= lon <= max_lon + grow_lon):
            return False
    if q.bbox is not None:
        west, south, east, north = q.bbox
        if max_lat < south or min_lat > north:
            return False
        if west <= east and (max_lon < west or min_lon > east):
            return False
    return True


def query_tileset(path: str | os.PathLike[str], q: FrameQuery) -> list[TileHit]:
    """:func:`query` over every tile of a tile set whose extent can match (the same order,
    ``top`` and ``limit`` over the whole set), each frame once (halo copies are left out).
    The ``_enu`` filters are in the set's datum; a Web-Mercator set refuses them (its tiles
    each have a datum of their own)."""
    path = Path(path)
    tileset = TileSet.read(path)
    if (q.near_enu is not None or q.bbox_enu is not None) and \
            not isinstance(tileset.grid, EnuGrid):
        raise QueryError(f"{path}: the tiles of a Web-Mercator tile set each have their own "
                         "frame; use --near or --bbox (latitude and longitude)")
    hits: list[TileHit] = []
    per_tile = replace(q, limit=None)
    files = TileFiles(path)
    for tile in tileset.tiles:
        if not _tile_may_match(tile, q):
            continue
        with files.open(tile) as sfmap:
            map_path = sfmap.path
            found = query(sfmap, per_tile)
        for k, index in enumerate(found.indices):
            if tile.owned_count is not None and index >= tile.owned_count:
                continue  # a halo copy: the tile owning the frame reports it
            hits.append(TileHit(tile.key, map_path, int(index),
                                None if found.distance_m is None else float(found.distance_m[k]),
                                None if found.similarity is None else float(found.similarity[k])))
    if q.image is not None:
        hits.sort(key=lambda h: -(h.similarity or 0.0))
        hits = hits[:q.top]
    elif q.near is not None:
        hits.sort(key=lambda h: h.distance_m or 0.0)
    return hits if q.limit is None else hits[:q.limit]
