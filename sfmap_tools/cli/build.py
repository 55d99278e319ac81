"""``sfmap build``: convert mapping output (KITTI, TUM RGB-D) into a map file."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_FAILURE, EXIT_USAGE, fail, print_json, progress_bar


class SourceFormat(StrEnum):
    kitti = "kitti"
    tum = "tum"


class DepthMode(StrEnum):
    auto = "auto"
    stereo = "stereo"
    none = "none"


def _parse_origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, h = (float(v) for v in text.split(","))
    except ValueError:
        raise typer.BadParameter("expected LAT,LON,H in degrees and metres") from None
    return lat, lon, h


def build_command(
    source: Annotated[Path, typer.Argument(help="Folder with the mapping output.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Map file to write "
                                         "(.sfmap.h5 or .sfmap.zip).")],
    source_format: Annotated[SourceFormat | None, typer.Option(
        "--format", help="Source layout; detected when unambiguous.")] = None,
    local: Annotated[bool, typer.Option(help="Write a map without geo-reference (datum "
                                              "'local'), for sources whose world frame is not "
                                              "ENU.")] = False,
    origin: Annotated[str | None, typer.Option(help="LAT,LON,H of the ENU origin, for sources "
                                                    "whose world frame already is ENU.")] = None,
    poses: Annotated[Path | None, typer.Option(help="KITTI: poses file (12 or 13 columns).")] = None,
    camera: Annotated[Path | None, typer.Option(help="TUM: camera JSON (model, width, height, "
                                                     "params).")] = None,
    depth: Annotated[DepthMode, typer.Option(help="KITTI: stereo depth when a right camera "
                                                  "exists (auto), always (stereo) or never.")]
    = DepthMode.auto,
    tolerance: Annotated[float, typer.Option(help="TUM: association tolerance, seconds.")] = 0.02,
    quality: Annotated[int, typer.Option(help="JPEG quality.", min=1, max=100)] = 60,
    grid_scale: Annotated[int, typer.Option(help="Depth grid = image size / this.", min=1)] = 8,
    overwrite: Annotated[bool, typer.Option(help="Replace OUTPUT if it exists.")] = False,
    json_output: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Build a map from KITTI odometry or TUM RGB-D output; prints frames read, written and
    dropped with the reason. Maps are written without descriptor sets for now.

    Example: sfmap build data/kitti/seq06 -o seq06.sfmap.h5 --local
    """
    from sfmap_format import Datum
    from sfmap_tools.build import SourceError, build, detect_format

    if not source.is_dir():
        raise fail(f"{source}: source folder not found", EXIT_USAGE)
    if local == (origin is not None):
        raise fail("give exactly one of --local (no geo-reference) and --origin LAT,LON,H",
                   EXIT_USAGE)
    if output.exists() and not overwrite:
        raise fail(f"{output}: output exists; pass --overwrite to replace it", EXIT_USAGE)
    datum = Datum.local() if local else Datum(**dict(zip(
        ("origin_lat_deg", "origin_lon_deg", "origin_height_m"), _parse_origin(origin or ""))))
    try:
        fmt = source_format.value if source_format else detect_format(source)
    except SourceError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    options = ({"poses": poses, "depth": depth.value} if fmt == "kitti"
               else {"camera_file": camera, "tolerance": tolerance})
    try:
        with progress_bar("importing", None, enabled=not json_output) as advance:
            summary = build(source, output, datum=datum, format=fmt, jpeg_quality=quality,
                            grid_scale=grid_scale, overwrite=overwrite,
                            importer_options=options,
                            progress=lambda done, total: advance(1))
    except SourceError as exc:
        raise fail(str(exc), EXIT_FAILURE) from None
    if json_output:
        print_json(summary.to_dict())
        return
    for warning in summary.warnings:
        typer.echo(f"warning: {warning}", err=True)
    typer.echo(f"{output}: read {summary.frames_read}, written {summary.frames_written} "
               f"({summary.frames_with_depth} with depth), dropped "
               f"{sum(summary.dropped.values())}")
    for reason, count in summary.dropped.items():
        typer.echo(f"  dropped {count}: {reason} (e.g. {', '.join(summary.examples[reason])})")
    for reason, count in summary.without_depth.items():
        typer.echo(f"  without depth {count}: {reason}")


def register(app: typer.Typer) -> None:
    app.command("build")(build_command)
