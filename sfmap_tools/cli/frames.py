"""``sfmap frames``: the frame table as JSON or CSV."""

from __future__ import annotations

import csv
import io
import sys
from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_USAGE, csv_cell, fail, refuse_output, strict_json
from .options import OVERWRITE


def frames_command(
    path: Annotated[Path, typer.Argument(help="Map file, or a tile-set manifest "
                                              "(*.sfmap-tiles.json).")],
    json_output: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
    csv_output: Annotated[bool, typer.Option("--csv", help="Print CSV with a header.")] = False,
    output: Annotated[Path | None, typer.Option(
        "-o", "--output", help="Write to this file instead of stdout.")] = None,
    overwrite: OVERWRITE = False,
) -> None:
    """Print one row per frame: ids, timestamp, pose (t, q w-first), lat/lon/height, blob
    sizes and scores. Of a tile set: each tile's own frames (not its halo copies), with a
    "tile" column first.

    Example: sfmap frames city.sfmap.h5 --csv -o frames.csv
    """
    from sfmap_format import open_map
    from sfmap_format.tiles import is_tileset_path
    from sfmap_format.writer import write_atomically
    from sfmap_tools.common.table import frame_rows

    if json_output == csv_output:
        raise fail("choose exactly one of --json and --csv", EXIT_USAGE)
    refuse_output(output, overwrite)
    if is_tileset_path(path):
        rows = _tileset_rows(path)
    else:
        with open_map(path) as sfmap:
            rows = frame_rows(sfmap)
    if json_output:
        text = strict_json(rows, indent=1) + "\n"
    else:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(rows[0]) if rows else [])
        writer.writeheader()
        writer.writerows({k: csv_cell(v) for k, v in row.items()} for row in rows)
        text = buffer.getvalue()
    if output is None:
        sys.stdout.write(text)
    else:
        write_atomically(output, text.encode("utf-8"), overwrite=overwrite)


def _tileset_rows(path: Path) -> list[dict[str, object]]:
    from sfmap_format.tiles import TileFiles, TileSet
    from sfmap_tools.common.table import frame_rows
    from sfmap_tools.tiles.write import owned_rows

    tileset = TileSet.read(path)
    rows: list[dict[str, object]] = []
    files = TileFiles(path)
    for tile in tileset.tiles:
        with files.open(tile) as sfmap:
            rows += [{"tile": tile.key, **row} for row in frame_rows(sfmap, owned_rows(tile))]
    return rows


def register(app: typer.Typer) -> None:
    app.command("frames")(frames_command)
