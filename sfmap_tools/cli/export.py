"""``sfmap export``: a map in the formats other tools read (COLMAP, GeoJSON)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_USAGE, echo, fail, print_json, progress_bar, refuse_output, strict_json
from .options import JSON, OVERWRITE


class ExportFormat(StrEnum):
    colmap = "colmap"
    geojson = "geojson"


def export_command(
    path: Annotated[Path, typer.Argument(help="Map file.")],
    to: Annotated[ExportFormat | None, typer.Option(help="What to write: colmap (a sparse "
                                                         "model folder with the images) or "
                                                         "geojson (a file).")] = None,
    output: Annotated[Path | None, typer.Option("-o", "--output", help="Folder (colmap) or "
                                                                        "file (geojson).")]
    = None,
    geojson: Annotated[Path | None, typer.Option(help="GeoJSON file to write (the same as "
                                                      "--to geojson -o FILE).")] = None,
    binary: Annotated[bool, typer.Option(help="COLMAP: the binary model (.bin) instead of "
                                              "text.")] = False,
    voxel: Annotated[float, typer.Option(help="COLMAP: depth cells of several frames within "
                                              "one voxel of this size (map units) become one "
                                              "3-D point.", min=1e-6)] = 0.1,
    overwrite: OVERWRITE = False,
    json_output: JSON = False,
) -> None:
    """Export a map for other tools. COLMAP: DIR/images/ (each frame's image as stored) and
    the model in DIR (cameras, images with world-to-camera poses, points3D lifted from the
    depth grids with tracks across frames, datum.json), read by colmap, pycolmap and the
    Gaussian-splatting tools. GeoJSON: one point per frame (WGS 84 lon/lat/height) with frame
    id, session, time, heading, blob sizes and scores, for QGIS or geojson.io. Each export
    says what the format could not carry.

    Example: sfmap export city.sfmap.h5 --to colmap -o city-colmap

    Example: sfmap export city.sfmap.h5 --geojson city-frames.geojson
    """
    if geojson is not None:
        if to not in (None, ExportFormat.geojson) or output is not None:
            raise fail("--geojson FILE is --to geojson -o FILE: give one of them", EXIT_USAGE)
        to, output = ExportFormat.geojson, geojson
    if to is None or output is None:
        raise fail("give --to colmap|geojson and -o OUTPUT (or --geojson FILE)", EXIT_USAGE)
    if to == ExportFormat.geojson:
        _geojson(path, output, overwrite, json_output)
        return
    from sfmap_format import open_map
    from sfmap_tools.exporters import export_colmap

    refuse_output(output, overwrite)
    with open_map(path) as sfmap:
        total = len(sfmap)
    with progress_bar("exporting", total, enabled=not json_output) as advance:
        report = export_colmap(path, output, binary=binary, voxel=voxel, overwrite=overwrite,
                               progress=advance)
    if json_output:
        print_json(report.to_dict())
        return
    echo(f"{output}: COLMAP {'binary' if binary else 'text'} model, {report.cameras} cameras, "
         f"{report.images} images, {report.points} points ({report.observations} "
         "observations)")
    for what, count in report.not_carried.items():
        echo(f"  not carried: {what} ({count})")


def _geojson(path: Path, output: Path, overwrite: bool, json_output: bool) -> None:
    from sfmap_format import open_map
    from sfmap_format.writer import write_atomically
    from sfmap_tools.common.geojson import frames_geojson

    refuse_output(output, overwrite)
    with open_map(path) as sfmap:
        collection = frames_geojson(sfmap)
    write_atomically(output, (strict_json(collection) + "\n").encode(), overwrite=overwrite)
    if json_output:
        print_json({"output": str(output), "format": "geojson",
                    "frames": len(collection["features"])})
        return
    echo(f"{output}: {len(collection['features'])} frames")


def register(app: typer.Typer) -> None:
    app.command("export")(export_command)
