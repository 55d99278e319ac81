"""``sfmap build``: convert mapping output (KITTI, TUM RGB-D) into a map file."""

from __future__ import annotations

from collections.abc import Iterator
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from .common import EXIT_USAGE, fail, parse_triple, progress_bar, report, spacing_line
from .georef import (
    KEEP_GRAVITY_HELP,
    MAX_TILT_HELP,
    UP_HELP,
    Loss,
    georef_options,
    gnss_fixes,
    print_georef,
)
from .options import JSON, OVERWRITE, REDACT, REDACT_METHOD, redact_options

if TYPE_CHECKING:
    from sfmap_tools.build import BuildSummary


class SourceFormat(StrEnum):
    generic = "generic"
    kitti = "kitti"
    tum = "tum"
    colmap = "colmap"
    kapture = "kapture"
    sfloc = "sfloc"
    nerfstudio = "nerfstudio"
    opensfm = "opensfm"
    meshroom = "meshroom"
    record3d = "record3d"
    stray = "stray"
    orbslam = "orbslam"
    metashape = "metashape"


class Scale(StrEnum):
    metric = "metric"
    unknown = "unknown"


class DepthMode(StrEnum):
    auto = "auto"
    stereo = "stereo"
    posed = "posed"
    none = "none"


def _importer_options(fmt: str, poses: Path | None, camera: Path | None, depth: DepthMode,
                      tolerance: float | None, images: Path | None,
                      time_unit: float, extrinsic: Path | None,
                      calib: Path | None, min_confidence: int | None) -> dict[str, Any]:
    """The importer's keyword options among the CLI's (each importer takes its own)."""
    if fmt == "sfloc":
        return {"images": images, "extrinsic": extrinsic, "calib": calib,
                **({} if tolerance is None else {"tolerance": tolerance})}
    if fmt in ("colmap", "metashape"):
        return {"images": images}
    if fmt == "kapture":
        return {"images": images, "time_unit_s": time_unit}
    if fmt == "kitti":
        return {"poses": poses, "depth": "none" if depth == DepthMode.posed else depth.value}
    if fmt == "tum":
        return {"camera_file": camera, "tolerance": 0.02 if tolerance is None else tolerance}
    if fmt == "generic":
        return {"tolerance": tolerance}
    if fmt == "orbslam":
        return {"camera_file": camera, "images": images,
                **({} if tolerance is None else {"tolerance": tolerance})}
    if fmt in ("record3d", "stray"):
        return {} if min_confidence is None else {"min_confidence": min_confidence}
    return {}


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
    georef: Annotated[bool, typer.Option(help="Geo-reference with the GNSS fixes the source "
                                              "ships (generic layout: 'gnss').")] = False,
    gnss: Annotated[Path | None, typer.Option(help="Geo-reference with these fixes (CSV or "
                                                   "NMEA, see sfmap georef).")] = None,
    exif: Annotated[Path | None, typer.Option(help="Geo-reference with the EXIF GPS of these "
                                                   "photos (matched by file stem).")] = None,
    georef_origin: Annotated[str, typer.Option(help="ENU origin when geo-referencing: first, "
                                                    "centroid or LAT,LON,H.")] = "first",
    lever_arm: Annotated[str, typer.Option(help="GNSS antenna in the camera frame, X,Y,Z m.")]
    = "0,0,0",
    rigid: Annotated[bool, typer.Option(help="Geo-reference without scale.")] = False,
    pose_graph: Annotated[bool, typer.Option(help="Refine poses with a pose graph when "
                                                  "geo-referencing.")] = False,
    time_offset: Annotated[float, typer.Option(help="Seconds from frame clock to GNSS "
                                                    "clock.")] = 0.0,
    keep_gravity: Annotated[bool, typer.Option(help=KEEP_GRAVITY_HELP)] = False,
    up: Annotated[str | None, typer.Option(help=UP_HELP)] = None,
    max_tilt: Annotated[float, typer.Option(help=MAX_TILT_HELP, min=0)] = 60.0,
    poses: Annotated[Path | None,
                     typer.Option(help="KITTI: poses file (12 or 13 columns).")] = None,
    camera: Annotated[Path | None, typer.Option(help="TUM, ORB-SLAM: camera file (JSON "
                                                     "or OpenCV YAML).")] = None,
    depth: Annotated[DepthMode, typer.Option(help="auto: the source's depth (KITTI: stereo when "
                                                  "a right camera exists); stereo: KITTI stereo "
                                                  "or fail; posed: dense, from "
                                                  "neighbouring frames with known poses "
                                                  "(plane sweep, docs/densify.md); none.")]
    = DepthMode.auto,
    tolerance: Annotated[float | None, typer.Option(help="TUM, generic, ORB-SLAM: pose "
                                                         "association tolerance, seconds "
                                                         "(default 0.02; ORB-SLAM 0.005).")]
    = None,
    images: Annotated[Path | None, typer.Option(help="COLMAP, kapture, Metashape: folder of the "
                                                     "images (COLMAP, kapture: the paths "
                                                     "are relative to); SF-Loc depth_video: "
                                                     "the keyframe images; ORB-SLAM: the "
                                                     "folder of rgb.txt or mav0/.")] = None,
    extrinsic: Annotated[Path | None, typer.Option(help="SF-Loc: OpenCV YAML with i_T_c "
                                                        "(camera-to-IMU).")] = None,
    calib: Annotated[Path | None, typer.Option(help="SF-Loc: calib txt (fx fy cx cy [k1 k2 p1 "
                                                    "p2]) when the map has none.")] = None,
    time_unit: Annotated[float, typer.Option(help="kapture: seconds per timestamp unit.")]
    = 1e-9,
    min_confidence: Annotated[int | None, typer.Option(
        help="Record3D, Stray Scanner: depth cells of lower ARKit confidence (0 low, 1 medium, "
             "2 high) are invalid (default 1).", min=0, max=2)] = None,
    quality: Annotated[int, typer.Option(help="JPEG quality.", min=1, max=100)] = 60,
    max_side: Annotated[int | None, typer.Option(help="Store images with their longer side "
                                                      "at most this many pixels (intrinsics "
                                                      "scaled exactly; never up).", min=16)]
    = None,
    grey: Annotated[bool, typer.Option(help="Store greyscale images (the localizer matches "
                                            "in grey; about 10 % smaller).")] = False,
    grid_scale: Annotated[int, typer.Option(help="Depth grid = image size / this.", min=1)] = 8,
    scale: Annotated[Scale | None, typer.Option(help="The source's unit: metric (metres) or "
                                                     "unknown (SfM, monocular SLAM: distances "
                                                     "are reported in map units); default: "
                                                     "what the source declares.")] = None,
    camera_id: Annotated[str | None, typer.Option(help="Name the source's camera (NAME-<id> "
                                                       "for each of several), e.g. to merge "
                                                       "two imports that both call theirs "
                                                       "cam0.")] = None,
    redact: REDACT = None,
    redact_method: REDACT_METHOD = "blur",
    overwrite: OVERWRITE = False,
    json_output: JSON = False,
) -> None:
    """Build a map from mapping output (generic layout, KITTI odometry, TUM RGB-D, COLMAP,
    kapture, SF-Loc, OpenSfM, Meshroom, nerfstudio, Record3D, Stray Scanner, ORB-SLAM,
    Metashape); prints frames read, written and dropped with the reason. The world frame is
    the source's own datum, --origin, --local, or GNSS geo-referencing (--georef, --gnss,
    --exif). Descriptor sets are kept where the source has them (SF-Loc).

    Example: sfmap build data/kitti/seq06 -o seq06.sfmap.h5 --local

    Example (a map to share): sfmap build photos/ -o street.sfmap.h5 --exif photos/ --georef
    --redact faces,plates
    """
    from sfmap_format import Datum
    from sfmap_tools.build import build
    from sfmap_tools.importers import SourceError, detect_format

    if not source.is_dir():
        raise fail(f"{source}: source folder not found", EXIT_USAGE)
    georeferencing = georef or gnss is not None or exif is not None
    if local + (origin is not None) + georeferencing > 1:
        raise fail("give at most one of --local, --origin and geo-referencing (--georef, "
                   "--gnss, --exif)", EXIT_USAGE)
    if output.exists() and not overwrite:
        raise fail(f"{output}: output exists; pass --overwrite to replace it", EXIT_USAGE)
    datum = None
    if local:
        datum = Datum.local()
    elif origin is not None:
        lat, lon, h = parse_triple(origin, "--origin", "LAT,LON,H in degrees and metres")
        datum = Datum(origin_lat_deg=lat, origin_lon_deg=lon, origin_height_m=h)
    fixes = gnss_fixes(gnss, exif) if gnss is not None or exif is not None else None
    options = georef_options(georef_origin, lever_arm, rigid, Loss.cauchy, pose_graph,
                             time_offset, 1.0, 3.0, keep_gravity, up,
                             max_tilt) if georeferencing else None
    try:
        fmt = source_format.value if source_format else detect_format(source)
    except SourceError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    with progress_bar("importing", None, enabled=not json_output) as advance:
        summary = build(source, output, datum=datum, format=fmt, jpeg_quality=quality,
                        max_side=max_side, grey=grey, camera_id=camera_id,
                        redact=redact_options(redact, redact_method),
                        scale=None if scale is None else scale.value,
                        grid_scale=grid_scale, overwrite=overwrite,
                        importer_options=_importer_options(fmt, poses, camera, depth,
                                                           tolerance, images, time_unit,
                                                           extrinsic, calib,
                                                           min_confidence),
                        georef=options, fixes=fixes,
                        depth="auto" if depth == DepthMode.stereo else depth.value,
                        progress=lambda done, total: advance(1))
    report(summary, json_output, lambda done: _summary_lines(done, output))
    if summary.georef is not None and not json_output:
        print_georef(summary.georef)


def _summary_lines(summary: BuildSummary, output: Path) -> Iterator[str]:
    yield (f"{output}: read {summary.frames_read}, written {summary.frames_written} "
           f"({summary.frames_with_depth} with depth), dropped {sum(summary.dropped.values())}")
    for reason, count in summary.dropped.items():
        yield f"  dropped {count}: {reason} (e.g. {', '.join(summary.examples[reason])})"
    for reason, count in summary.without_depth.items():
        shown = summary.without_depth_examples.get(reason, [])
        yield f"  without depth {count}: {reason}" + (
            f" (e.g. {', '.join(shown)})" if shown and count > 1 else "")
    for name, count in summary.regions_redacted.items():
        yield f"  redacted: {count} {name}"
    posed = summary.posed_depth
    if posed is not None:
        spacing = ("" if posed["neighbour_angle_deg"] is None else spacing_line(
            posed["neighbour_angle_deg"], posed["photo_set"], posed["min_confirming"]) + "; ")
        yield (f"  posed depth: {spacing}{posed['filled_fraction']:.1%} of the cells filled "
               f"in the second pass, {posed['grown_fraction']:.1%} grown from the frame's own")
    if summary.up is not None:
        vector = summary.up["up"]
        yield (f"  up: {'unknown' if vector is None else tuple(round(v, 3) for v in vector)} "
               f"({summary.up['source']})")


def register(app: typer.Typer) -> None:
    app.command("build")(build_command)
