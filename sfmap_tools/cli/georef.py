"""``sfmap georef``: move a map from its SLAM frame into ENU with GNSS fixes."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, cast

import typer

from .common import EXIT_FAILURE, EXIT_USAGE, echo, fail, parse_triple, print_json, progress_bar
from .options import JSON, OVERWRITE

if TYPE_CHECKING:
    from sfmap_tools.georef import GeorefOptions
    from sfmap_tools.georef.estimate import Origin

KEEP_GRAVITY_HELP = ("Fit yaw, translation (and scale) only, keeping the source's roll and "
                     "pitch (automatic when the fixes lie on a line).")
UP_HELP = ("The source frame's up axis X,Y,Z when gravity is kept (default: the cameras' mean "
           "up, else the trajectory's plane normal).")
MAX_TILT_HELP = ("Refuse a fit that leaves the cameras' down axes a median of more than this "
                 "many degrees from ENU down; 180 turns the gate off (aerial sources).")


class Loss(StrEnum):
    cauchy = "cauchy"
    huber = "huber"


def gnss_fixes(gnss: Path | None, exif: Path | None) -> Any:
    """Fixes from a CSV/NMEA file or from the EXIF of a folder of photos (exactly one)."""
    from sfmap_tools.georef.gnss import fixes_from_exif, read_fixes

    if (gnss is None) == (exif is None):
        raise fail("give exactly one of --gnss FILE and --exif PHOTO_FOLDER", EXIT_USAGE)
    if gnss is not None:
        return read_fixes(gnss)
    assert exif is not None
    if not exif.is_dir():
        raise fail(f"{exif}: photo folder not found", EXIT_USAGE)
    photos = sorted(p for p in exif.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))
    fixes = fixes_from_exif(photos)
    if len(fixes) == 0:
        raise fail(f"{exif}: no photo has EXIF GPS tags", EXIT_USAGE)
    return fixes


def georef_options(origin: str, lever_arm: str, rigid: bool, loss: Loss, pose_graph: bool,
                   time_offset: float, max_gap: float, outlier_factor: float,
                   keep_gravity: bool = False, up: str | None = None,
                   max_tilt: float = 60.0) -> GeorefOptions:
    """The fit's options from CLI values."""
    from sfmap_tools.georef import GeorefOptions

    return GeorefOptions(
        keep_gravity=keep_gravity,
        up=None if up is None else parse_triple(up, "--up", "X,Y,Z of the source's up axis"),
        max_tilt_deg=None if max_tilt >= 180 else max_tilt,
        origin=cast("Origin", origin) if origin in ("first", "centroid") else parse_triple(
            origin, "--origin", "first, centroid or LAT,LON,H"),
        lever_arm=parse_triple(lever_arm, "--lever-arm", "X,Y,Z in metres"),
        with_scale=not rigid, loss=loss.value, pose_graph=pose_graph,
        time_offset_s=time_offset, max_gap_s=max_gap, outlier_factor=outlier_factor)


def georef_command(
    source: Annotated[Path, typer.Argument(help="Map to geo-reference (usually datum 'local').")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Geo-referenced map to write.")],
    gnss: Annotated[Path | None, typer.Option(help="GNSS fixes: CSV (time_s, lat_deg, lon_deg, "
                                                   "height_m[, sigma_h_m, sigma_v_m]) or NMEA.")]
    = None,
    exif: Annotated[Path | None, typer.Option(help="Folder of the source photos: EXIF GPS, "
                                                   "matched to frames by file stem.")] = None,
    origin: Annotated[str, typer.Option(help="ENU origin: first (fix), centroid or LAT,LON,H.")]
    = "first",
    lever_arm: Annotated[str, typer.Option(help="Antenna position in the camera frame, "
                                                "X,Y,Z metres.")] = "0,0,0",
    rigid: Annotated[bool, typer.Option(help="Fit a rigid transform (no scale) for metric "
                                             "trajectories.")] = False,
    loss: Annotated[Loss, typer.Option(help="Robust loss of the re-weighting.")] = Loss.cauchy,
    pose_graph: Annotated[bool, typer.Option(help="Refine every pose with a pose graph "
                                                  "(odometry + GNSS factors).")] = False,
    time_offset: Annotated[float, typer.Option(help="Seconds added to frame times to reach the "
                                                    "GNSS clock (e.g. 18 for GPS vs UTC).")] = 0.0,
    max_gap: Annotated[float, typer.Option(help="Longest frame gap a fix may fall in, s.")] = 1.0,
    outlier_factor: Annotated[float, typer.Option(help="Reject fixes beyond this many robust "
                                                       "residual scales.")] = 3.0,
    keep_gravity: Annotated[bool, typer.Option(help=KEEP_GRAVITY_HELP)] = False,
    up: Annotated[str | None, typer.Option(help=UP_HELP)] = None,
    max_tilt: Annotated[float, typer.Option(help=MAX_TILT_HELP, min=0)] = 60.0,
    overwrite: OVERWRITE = False,
    json_output: JSON = False,
) -> None:
    """Estimate the similarity from the map's trajectory to ENU with GNSS fixes (robust
    Umeyama, optional pose graph), then write the map in that datum. Prints scale, residual
    RMSE, rejected fixes and the degrees of freedom fitted and kept. Fixes that cannot
    determine heading or scale are refused; fixes on a line keep the source's gravity.

    Example: sfmap georef slam.sfmap.h5 --gnss fixes.nmea --pose-graph -o geo.sfmap.h5
    """
    from sfmap_tools.georef.estimate import GeorefError, georef_map

    if output.exists() and not overwrite:
        raise fail(f"{output}: output exists; pass --overwrite to replace it", EXIT_USAGE)
    fixes = gnss_fixes(gnss, exif)
    options = georef_options(origin, lever_arm, rigid, loss, pose_graph, time_offset, max_gap,
                             outlier_factor, keep_gravity, up, max_tilt)
    try:
        with progress_bar("writing", None, enabled=not json_output) as advance:
            result = georef_map(source, output, fixes, options=options, overwrite=overwrite,
                                progress=advance)
    except GeorefError as exc:
        raise fail(f"{source}: {exc}", EXIT_FAILURE) from None
    report = result.to_dict()
    if json_output:
        print_json(report)
        return
    print_georef(report)


def print_georef(report: dict[str, Any]) -> None:
    datum = report["datum"]
    echo(f"datum origin {datum['origin_lat_deg']:.7f}, {datum['origin_lon_deg']:.7f}, "
               f"{datum['origin_height_m']:.2f} m; scale {report['scale']:.5f}, yaw "
               f"{report['yaw_deg']:.2f} deg")
    echo(f"fixes: {report['fixes_total']} read, {report['fixes_associated']} on the "
               f"trajectory, {report['fixes_rejected']} rejected as outliers")
    echo(f"residual RMSE {report['rmse_m']:.3f} m (horizontal "
               f"{report['rmse_horizontal_m']:.3f} m)")
    if report["pose_graph"]:
        echo(f"after the pose graph: {report['rmse_refined_m']:.3f} m")
    if report.get("fitted"):
        kept = ", ".join(report["kept"]) or "nothing"
        up = f" (gravity: {report['up_source']})" if report["up_source"] else ""
        echo(f"fitted {', '.join(report['fitted'])}; kept {kept}{up}; cameras' median "
                   f"tilt {report['camera_tilt_median_deg']:.1f} deg")
    for warning in report.get("warnings") or []:
        echo(f"warning: {warning}", err=True)


def register(app: typer.Typer) -> None:
    app.command("georef")(georef_command)
