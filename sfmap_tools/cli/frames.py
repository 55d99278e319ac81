"""``sfmap frames``: the frame table as JSON or CSV."""

from __future__ import annotations

import csv
import sys
from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_USAGE, fail, print_json


def frames_command(
    path: Annotated[Path, typer.Argument(help="Map file.")],
    json_output: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
    csv_output: Annotated[bool, typer.Option("--csv", help="Print CSV with a header.")] = False,
    output: Annotated[Path | None, typer.Option("-o", "--output",
                                                help="Write to this file instead of stdout.")] = None,
) -> None:
    """Print one row per frame: ids, timestamp, pose (t, q w-first), lat/lon/height, blob
    sizes and scores.

    Example: sfmap frames city.sfmap.h5 --csv -o frames.csv
    """
    from sfmap_format import open_map
    from sfmap_tools.table import frame_rows

    if json_output == csv_output:
        raise fail("choose exactly one of --json and --csv", EXIT_USAGE)
    with open_map(path) as sfmap:
        rows = frame_rows(sfmap)
    handle = open(output, "w", newline="", encoding="utf-8") if output else sys.stdout
    try:
        if json_output:
            if output:
                import json
                json.dump(rows, handle, indent=1)
            else:
                print_json(rows)
        else:
            fields = list(rows[0]) if rows else []
            writer = csv.DictWriter(handle, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
    finally:
        if output:
            handle.close()


def register(app: typer.Typer) -> None:
    app.command("frames")(frames_command)
