"""``sfmap export``: a map in the formats other tools read (COLMAP, GeoJSON)."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from .common import (
    EXIT_USAGE,
    echo,
    fail,
    print_json,
    progress_bar,
    refuse_output,
    report,
    strict_json,
)
from .options import JSON, OVERWRITE


class ExportFormat(StrEnum):
    colmap = "colmap"
    kapture = "kapture"
    nerfstudio = "nerfstudio"
    geojson = "geojson"


def export_command(
    path: Annotated[Path, typer.Argument(help="Map file.")],
    to: Annotated[ExportFormat | None, typer.Option(help="What to write: colmap (a sparse "
                                                         "model folder with the images), "
                                                         "kapture or nerfstudio (a dataset "
                                                         "folder) or "
                                                         "geojson (a file).")] = None,
    output: Annotated[Path | None, typer.Option("-o", "--output", help="Folder (colmap, "
                                                                        "kapture) or file "
                                                                        "(geojson).")]
    = None,
    geojson: Annotated[Path | None, typer.Option(help="GeoJSON file to write (the same as "
                                                      "--to geojson -o FILE).")] = None,
    binary: Annotated[bool, typer.Option(help="COLMAP: the binary model (.bin) instead of "
                                              "text.")] = False,
    voxel: Annotated[float, typer.Option(help="COLMAP, kapture, nerfstudio: depth cells of several "
                                              "frames within one voxel of this size (map "
                                              "units) become one 3-D point.", min=1e-6)] = 0.1,
    undistort: Annotated[bool, typer.Option(help="COLMAP: pinhole cameras and undistorted "
                                                 "images (JPEG, quality 95), the widest view "
                                                 "with no blank pixel, as the reference "
                                                 "Gaussian-splatting trainer requires.")]
    = False,
    overwrite: OVERWRITE = False,
    json_output: JSON = False,
) -> None:
    """Export a map for other tools. COLMAP: DIR/images/ (each frame's image as stored) and
    the model in DIR (cameras, images with world-to-camera poses, points3D lifted from the
    depth grids with tracks across frames, datum.json), read by colmap, pycolmap and the
    Gaussian-splatting tools. kapture: sensors, world-to-camera trajectories, camera records
    with the images, depth maps, the depth cells as the sparse model's points3d.txt, GNSS
    records of the camera positions (geo-referenced maps), read by the kapture tools.
    nerfstudio: transforms.json (OpenGL camera-to-world, intrinsics +0.5 px) with the
    images, 16-bit millimetre depth and sparse_pc.ply (the depth cells as a coloured cloud,
    what splatfacto starts from), for ns-train. GeoJSON: one point per frame
    (WGS 84 lon/lat/height) with frame id, session, time, heading, blob sizes and scores, for
    QGIS or geojson.io. Each export says what the format could not carry. --undistort
    (COLMAP) resamples the images of distorted cameras (fisheye included) to pinhole ones.

    Example: sfmap export city.sfmap.h5 --to colmap -o city-colmap

    Example (for Gaussian splatting): sfmap export phone.sfmap.h5 --to colmap --undistort -o
    phone-colmap

    Example: sfmap export city.sfmap.h5 --geojson city-frames.geojson
    """
    if geojson is not None:
        if to not in (None, ExportFormat.geojson) or output is not None:
            raise fail("--geojson FILE is --to geojson -o FILE: give one of them", EXIT_USAGE)
        to, output = ExportFormat.geojson, geojson
    if to is None or output is None:
        raise fail("give --to colmap|kapture|nerfstudio|geojson and -o OUTPUT (or --geojson "
                   "FILE)", EXIT_USAGE)
    if to != ExportFormat.colmap and (binary or undistort):
        raise fail(f"--{'binary' if binary else 'undistort'} is an option of --to colmap",
                   EXIT_USAGE)
    if to == ExportFormat.geojson and voxel != 0.1:
        raise fail("--voxel is an option of --to colmap, kapture and nerfstudio", EXIT_USAGE)
    if to == ExportFormat.geojson:
        _geojson(path, output, overwrite, json_output)
        return
    from sfmap_format import open_map
    from sfmap_tools.exporters import export_colmap, export_kapture, export_nerfstudio

    refuse_output(output, overwrite)
    with open_map(path) as sfmap:
        total = len(sfmap)
    with progress_bar("exporting", total, enabled=not json_output) as advance:
        if to == ExportFormat.colmap:
            done: Any = export_colmap(path, output, binary=binary, voxel=voxel,
                                      undistort=undistort, overwrite=overwrite,
                                      progress=advance)
            what = (f"COLMAP {'binary' if binary else 'text'} model, {done.cameras} cameras, "
                    f"{done.images} images, {done.points} points ({done.observations} "
                    "observations)" + (f", {done.undistorted} cameras undistorted"
                                       if undistort else ""))
        elif to == ExportFormat.kapture:
            done = export_kapture(path, output, voxel=voxel, overwrite=overwrite,
                                  progress=advance)
            what = (f"kapture, {done.sensors} sensors, {done.images} images, "
                    f"{done.points} points, {done.gnss_records} GNSS records")
        else:
            done = export_nerfstudio(path, output, voxel=voxel, overwrite=overwrite,
                                     progress=advance)
            what = (f"nerfstudio, {done.images} images, {done.depth_images} depth images, "
                    f"{done.points} points")
    report(done, json_output, lambda result: [f"{output}: {what}", *(
        f"  not carried: {k} ({v})" for k, v in result.not_carried.items())])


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
