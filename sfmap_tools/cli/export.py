"""``sfmap export``: frame positions for GIS tools."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import echo, refuse_output, strict_json


def export_command(
    path: Annotated[Path, typer.Argument(help="Map file (geo-referenced).")],
    geojson: Annotated[Path, typer.Option(help="GeoJSON file to write (one point per frame).")],
    overwrite: Annotated[bool, typer.Option(help="Replace the output if it exists.")] = False,
) -> None:
    """Export the frames as GeoJSON points (WGS 84 lon/lat/height) with frame id, session,
    time, heading, blob sizes and scores as properties, for QGIS or geojson.io.

    Example: sfmap export city.sfmap.h5 --geojson city-frames.geojson
    """
    from sfmap_format import open_map
    from sfmap_format.writer import write_atomically
    from sfmap_tools.common.geojson import frames_geojson

    refuse_output(geojson, overwrite)
    with open_map(path) as sfmap:
        collection = frames_geojson(sfmap)
    write_atomically(geojson, (strict_json(collection) + "\n").encode(), overwrite=overwrite)
    echo(f"{geojson}: {len(collection['features'])} frames")


def register(app: typer.Typer) -> None:
    app.command("export")(export_command)
