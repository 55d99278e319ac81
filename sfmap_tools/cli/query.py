"""``sfmap query`` and ``sfmap subset``: the frames of a map by place, view, session, time,
score and image (filters combine with AND)."""

from __future__ import annotations

import csv
import io
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from .common import EXIT_USAGE, csv_cell, echo, fail, print_json, progress_bar, refuse_output, safe
from .options import JSON, OVERWRITE

NEAR = Annotated[str | None, typer.Option(
    help="LAT,LON[,H] of the query point (geo-referenced maps); without H the distance is "
         "horizontal.")]
NEAR_ENU = Annotated[str | None, typer.Option(
    "--near-enu", help="X,Y[,Z] of the query point in the map's own frame (any map).")]
RADIUS = Annotated[float | None, typer.Option(help="Radius around the query point, metres.",
                                              min=0.0)]
BBOX = Annotated[str | None, typer.Option(
    help="WEST,SOUTH,EAST,NORTH in degrees (west > east crosses 180 degrees).")]
BBOX_ENU = Annotated[str | None, typer.Option(
    "--bbox-enu", help="XMIN,YMIN,XMAX,YMAX in the map's own frame, metres.")]
HEADING = Annotated[float | None, typer.Option(
    help="Viewing direction, compass degrees (0 north, 90 east).")]
GATE = Annotated[float, typer.Option(help="Largest difference from --heading, degrees.",
                                     min=0.0, max=180.0)]
SESSION = Annotated[list[str] | None, typer.Option(help="Session id (repeat for several).")]
SINCE = Annotated[str | None, typer.Option(
    help="From this time: ISO 8601 (UTC unless an offset is given) or nanoseconds.")]
UNTIL = Annotated[str | None, typer.Option(help="Up to this time (as --since).")]
SCORE = Annotated[list[str] | None, typer.Option(
    help="Score condition NAME<VALUE, NAME>=VALUE, ... (repeatable), e.g. freshness>1.")]
IMAGE = Annotated[Path | None, typer.Option(
    help="Query image: the frames most similar to it by the map's global descriptors.")]
TOP = Annotated[int, typer.Option(help="With --image: how many frames to keep.", min=1)]
SET = Annotated[str | None, typer.Option("--set", help="With --image: the descriptor set "
                                                       "(default: the map's only VLAD set).")]
LIMIT = Annotated[int | None, typer.Option(help="At most this many frames.", min=0)]
REDACTED = Annotated[bool | None, typer.Option(
    "--redacted/--not-redacted", help="Frames whose image was (was not) examined for every "
                                      "redaction class the map records (spec REDACT).")]


def _numbers(text: str | None, option: str, counts: tuple[int, ...]) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise fail(f"{option} {text!r}: expected {' or '.join(map(str, counts))} "
                   "comma-separated numbers", EXIT_USAGE) from None
    if len(values) not in counts or not all(abs(v) < float("inf") for v in values):
        raise fail(f"{option} {text!r}: expected {' or '.join(map(str, counts))} finite "
                   "comma-separated numbers", EXIT_USAGE)
    return values


def _times(since: str | None, until: str | None, parse: Any) -> dict[str, Any]:
    """``--since`` / ``--until`` as FrameQuery fields: nanoseconds as stored, or calendar
    times (converted to each frame's time system)."""
    out: dict[str, Any] = {}
    for key, text in (("since", since), ("until", until)):
        if text is not None:
            value = parse(text)
            out[f"{key}_ns" if isinstance(value, int) else f"{key}_utc"] = value
    return out


def build_query(near: str | None, near_enu: str | None, radius: float | None,
                bbox: str | None, bbox_enu: str | None, heading: float | None, gate: float,
                session: list[str] | None, since: str | None, until: str | None,
                score: list[str] | None, image: Path | None, top: int, descriptor_set: str | None,
                limit: int | None, redacted: bool | None = None) -> Any:
    """The :class:`~sfmap_tools.query.FrameQuery` of the command-line filters."""
    from sfmap_tools.common.imageio import read_image
    from sfmap_tools.query.frames import FrameQuery, parse_score, parse_time

    pixels = None
    if image is not None:
        import cv2

        pixels, reason = read_image(image)
        if pixels is None:
            raise fail(f"{image}: {reason}", EXIT_USAGE)
        if pixels.ndim == 3:
            pixels = cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)
    return FrameQuery(  # a QueryError is a usage error (exit 2) as it is
        near=_numbers(near, "--near", (2, 3)),
        near_enu=_numbers(near_enu, "--near-enu", (2, 3)),
        radius_m=radius, bbox=_numbers(bbox, "--bbox", (4,)),  # type: ignore[arg-type]
        bbox_enu=_numbers(bbox_enu, "--bbox-enu", (4,)),  # type: ignore[arg-type]
        heading_deg=heading, gate_deg=gate, sessions=tuple(session or ()),
        **_times(since, until, parse_time),
        scores=tuple(parse_score(s) for s in score or ()), image=pixels, top=top,
        descriptor_set=descriptor_set, limit=limit, redacted=redacted)


def query_command(
    path: Annotated[Path, typer.Argument(help="Map file, or a tile-set manifest "
                                              "(*.sfmap-tiles.json).")],
    near: NEAR = None, near_enu: NEAR_ENU = None, radius: RADIUS = None, bbox: BBOX = None,
    bbox_enu: BBOX_ENU = None, heading: HEADING = None, gate: GATE = 45.0,
    session: SESSION = None, since: SINCE = None, until: UNTIL = None, score: SCORE = None,
    image: IMAGE = None, top: TOP = 10, descriptor_set: SET = None, limit: LIMIT = None,
    redacted: REDACTED = None,
    json_output: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
    csv_output: Annotated[bool, typer.Option("--csv", help="Print CSV with a header.")] = False,
    geojson: Annotated[bool, typer.Option("--geojson", help="Print a GeoJSON "
                                                           "FeatureCollection.")] = False,
) -> None:
    """Print the frames that pass every filter given (AND), nearest first with a query point,
    most similar first with an image, else in file order; each row says the distance and
    similarity it matched with.

    Example: sfmap query city.sfmap.h5 --near 30.5290,114.3560 --radius 50 --heading 90
    """
    from sfmap_format import SfmapError, open_map
    from sfmap_format.tiles import is_tileset_path
    from sfmap_tools.common.errors import ToolError
    from sfmap_tools.common.geojson import frames_geojson
    from sfmap_tools.common.table import frame_rows
    from sfmap_tools.query.frames import query

    if json_output + csv_output + geojson > 1:
        raise fail("choose at most one of --json, --csv and --geojson", EXIT_USAGE)
    q = build_query(near, near_enu, radius, bbox, bbox_enu, heading, gate, session, since,
                    until, score, image, top, descriptor_set, limit, redacted)
    try:
        if is_tileset_path(path):
            rows, features = _tileset_rows(path, q, geojson)
        else:
            with open_map(path, lazy=True) as sfmap:
                result = query(sfmap, q)
                rows = frame_rows(sfmap, result.indices)
                features = frames_geojson(sfmap, result.indices)["features"] if geojson else []
            for k, row in enumerate(rows):
                row["distance_m"] = None if result.distance_m is None \
                    else float(result.distance_m[k])
                row["similarity"] = None if result.similarity is None \
                    else float(result.similarity[k])
    except ToolError as exc:  # QueryError, a local map as GeoJSON, no descriptor set
        raise fail(str(exc), EXIT_USAGE) from None
    except SfmapError:
        raise  # a damaged map: the CLI's failure status, not a usage error
    except ValueError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    if geojson:
        for feature, row in zip(features, rows):
            feature["properties"].update({k: row[k] for k in ("distance_m", "similarity",
                                                              "tile") if k in row})
        print_json({"type": "FeatureCollection", "name": path.name, "features": features})
    elif json_output:
        print_json(rows)
    elif csv_output:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else ["frame_id"])
        writer.writeheader()
        writer.writerows({k: csv_cell(v) for k, v in row.items()} for row in rows)
        sys.stdout.write(buffer.getvalue())
    else:
        _table(rows)


def _tileset_rows(path: Path, q: Any, geojson: bool
                  ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Rows (and GeoJSON features) of a tile-set query, in result order, with each tile key."""
    from sfmap_format import open_map
    from sfmap_tools.common.geojson import frames_geojson
    from sfmap_tools.common.table import frame_rows
    from sfmap_tools.query.frames import query_tileset

    hits = query_tileset(path, q)
    rows: list[dict[str, Any]] = [{} for _ in hits]
    features: list[dict[str, Any]] = [{} for _ in hits] if geojson else []
    for map_path in dict.fromkeys(h.map_path for h in hits):
        where = [k for k, h in enumerate(hits) if h.map_path == map_path]
        indices = [hits[k].index for k in where]
        with open_map(map_path, lazy=True) as sfmap:
            for k, row in zip(where, frame_rows(sfmap, indices)):
                rows[k] = {"tile": hits[k].tile, **row, "distance_m": hits[k].distance_m,
                           "similarity": hits[k].similarity}
            if geojson:
                for k, feature in zip(where, frames_geojson(sfmap, indices)["features"]):
                    features[k] = feature
    return rows, features


def _table(rows: list[dict[str, Any]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table("frame", "session", "time ns", "x", "y", "z", "distance m", "similarity")
    for row in rows:
        table.add_row(safe(row["frame_id"]), safe(row["session_id"]), str(row["timestamp_ns"]),
                      f"{row['tx']:.2f}", f"{row['ty']:.2f}", f"{row['tz']:.2f}",
                      "" if row["distance_m"] is None else f"{row['distance_m']:.2f}",
                      "" if row["similarity"] is None else f"{row['similarity']:.3f}")
    Console().print(table)
    echo(f"{len(rows)} frames", err=True)


def subset_command(
    path: Annotated[Path, typer.Argument(help="Map file, or a tile-set manifest "
                                              "(*.sfmap-tiles.json).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Map to write.")],
    near: NEAR = None, near_enu: NEAR_ENU = None, radius: RADIUS = None, bbox: BBOX = None,
    bbox_enu: BBOX_ENU = None, heading: HEADING = None, gate: GATE = 45.0,
    session: SESSION = None, since: SINCE = None, until: UNTIL = None, score: SCORE = None,
    image: IMAGE = None, top: TOP = 10, descriptor_set: SET = None, limit: LIMIT = None,
    redacted: REDACTED = None,
    overwrite: OVERWRITE = False,
    json_output: JSON = False,
) -> None:
    """Write the frames that pass the filters (as sfmap query) as a new map: blobs copied
    byte for byte, descriptor sets kept, sessions reduced to those present, the filter
    recorded in the provenance. From a tile set: one map of the matching frames of all its
    tiles, poses in the datum of the first tile with a match.

    Example: sfmap subset city.sfmap.h5 --near 30.5290,114.3560 --radius 1000 -o depot.sfmap.h5
    """
    from sfmap_format import SfmapError, open_map
    from sfmap_format.tiles import is_tileset_path
    from sfmap_tools.common.errors import ToolError
    from sfmap_tools.query.frames import subset, subset_tileset

    refuse_output(output, overwrite, path)
    q = build_query(near, near_enu, radius, bbox, bbox_enu, heading, gate, session, since,
                    until, score, image, top, descriptor_set, limit, redacted)
    tileset = is_tileset_path(path)
    total = None
    if not tileset:
        with open_map(path, lazy=True) as sfmap:
            total = len(sfmap)
    try:
        with progress_bar("copying", total, enabled=not json_output) as advance:
            summary = (subset_tileset if tileset else subset)(path, output, q,
                                                              overwrite=overwrite,
                                                              progress=advance)
    except ToolError as exc:  # QueryError, MergeError, or no descriptor set for --image
        raise fail(str(exc), EXIT_USAGE) from None
    except SfmapError:
        raise  # a damaged map
    except ValueError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    if json_output:
        print_json(summary.to_dict())
        return
    for warning in summary.warnings:
        echo(f"warning: {safe(warning)}", err=True)
    tiles = f" from {len(summary.tiles)} tiles" if summary.tiles else ""
    echo(f"{output}: {summary.frames_out} of {summary.frames_in} frames{tiles} "
         f"({len(summary.sessions)} sessions), {summary.bytes_out:,} bytes in "
         f"{summary.seconds:.1f} s")


def register(app: typer.Typer) -> None:
    app.command("query")(query_command)
    app.command("subset")(subset_command)
