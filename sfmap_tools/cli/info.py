"""``sfmap info``: what a map holds and what it costs (the paper's storage-table columns)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from .common import echo, print_json, safe


def info_command(
    path: Annotated[Path, typer.Argument(help="Map file, or a tile-set manifest "
                                              "(*.sfmap-tiles.json).")],
    json_output: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False,
) -> None:
    """Summarise a map: frames, sessions, datum, extent, cameras, descriptor sets, storage
    by part, road length covered, MB per km and frame spacing.

    Of a tile set: its grid, tiles, frames (owned, and halo copies) and bytes.

    Example: sfmap info city.sfmap.h5 --json
    """
    from sfmap_format import open_map
    from sfmap_format.tiles import is_tileset_path
    from sfmap_tools.curate.stats import map_summary

    if is_tileset_path(path):
        _tileset_info(path, json_output)
        return
    with open_map(path) as sfmap:
        summary = map_summary(sfmap)
    if json_output:
        print_json(summary)
    else:
        _print_summary(summary)


def _tileset_info(path: Path, json_output: bool) -> None:
    from sfmap_tools.tiles.write import tileset_summary

    summary = tileset_summary(path)
    if json_output:
        print_json(summary)
        return
    grid = summary["grid"]
    if grid["scheme"] == "enu":
        d = grid["datum"]
        where = (f"ENU squares of {grid['size_m']:g} m, halo {grid['halo_m']:g} m, at "
                 f"{d['origin_lat_deg']:.7f}, {d['origin_lon_deg']:.7f}, "
                 f"{d['origin_height_m']:.2f} m")
    else:
        where = f"Web-Mercator XYZ zoom {grid['zoom']}"
    echo(f"{path}: tile set {summary['format_version']} {summary['tileset_id']}, {where}")
    per_frame = summary["bytes_per_frame"]
    echo(f"tiles {summary['tiles']} (largest {summary['largest_tile_frames']} frames), frames "
         f"{summary['frames']} (+{summary['halo_copies']} halo copies), "
         f"{summary['bytes'] / 1e6:.2f} MB"
         + ("" if per_frame is None else f", {per_frame / 1000:.1f} kB/frame")
         + (f"; {summary['missing_files']} tile files missing" if summary["missing_files"]
            else ""))


def _fmt(value: float | None, unit: str, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f} {unit}"


def _print_summary(s: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    datum = s["datum"]
    where = ("local (not geo-referenced)" if datum["kind"] == "local" else
             f"ENU at {datum['origin_lat_deg']:.7f}, {datum['origin_lon_deg']:.7f}, "
             f"{datum['origin_height_m']:.2f} m ({safe(datum['crs'])})")
    console.print(f"[bold]{safe(s['path'])}[/]  sfmap {safe(s['format_version'])} "
                  f"({s['encoding']}), map {safe(s['map_id'])}", highlight=False)
    sigma = f", {s['frames_with_depth_sigma']} with its sigma" \
        if s["frames_with_depth_sigma"] else ""
    console.print(f"frames {s['frames']} ({s['frames_with_depth']} with depth{sigma}), "
                  f"sessions {len(s['sessions'])}, datum {where}", highlight=False)
    for session in s["sessions"]:
        console.print(f"  session {safe(session['session_id'])}: {session['frames']} frames "
                      f"{safe(session['name'])}", highlight=False)
    for camera in s["cameras"]:
        console.print(f"  camera {safe(camera['camera_id'])}: {safe(camera['model'])} "
                      f"{camera['width']}x{camera['height']}", highlight=False)
    for d in s["descriptor_sets"]:
        console.print(f"  descriptors {safe(d['name'])}: {safe(d['model'])} {safe(d['dtype'])}",
                      highlight=False)
    console.print(f"  images: {', '.join(c.upper() for c in s['image_codecs']) or 'none'}",
                  highlight=False)
    for line in _redaction_lines(s["redaction"], s["frames"]):
        console.print(line, highlight=False)
    table = Table("part", "bytes", "per frame", "share")
    storage = s["storage_bytes"]
    parts = ("images", "depth", "depth_sigma", "descriptor_rows", "descriptor_params",
             "metadata")
    frames = max(s["frames"], 1)
    for part in parts:
        if part == "depth_sigma" and not storage[part]:
            continue
        share = storage[part] / storage["file"] * 100 if storage["file"] else 0.0
        per_frame = "once" if part == "descriptor_params" else f"{storage[part] / frames:,.0f}"
        table.add_row(part.replace("_", " "), f"{storage[part]:,}", per_frame, f"{share:.1f} %")
    table.add_row("file", f"{storage['file']:,}", f"{storage['file'] / frames:,.0f}", "")
    console.print(table)
    per_frame = _fmt((s['bytes_per_frame'] or 0) / 1000, 'kB/frame', 1)
    if s["scale"] != "metric":
        console.print(f"scale unknown (local datum without metric scale): path "
                      f"{_fmt(s['road_length_map_units'], 'map units', 3)}; no km or MB/km; "
                      f"{per_frame}", highlight=False)
        return
    console.print(f"road covered {_fmt(s['road_length_m'] / 1000, 'km', 3)}, "
                  f"{_fmt(s['mb_per_km'], 'MB/km')}, spacing {_fmt(s['mean_spacing_m'], 'm')} "
                  f"(nearest neighbour {_fmt(s['mean_nn_distance_m'], 'm')}), "
                  f"{per_frame}; a 1 km map at this spacing: "
                  f"{_fmt(s['mb_per_km_projected'], 'MB/km')}", highlight=False)


def _redaction_lines(redaction: dict[str, Any] | None, frames: int) -> list[str]:
    if redaction is None:
        return ["  redaction: none (images as captured)"]
    examined = redaction["frames_redacted"]
    lines = [f"  redaction: {examined} of {frames} frames examined for every class"]
    for name, counts in redaction["classes"].items():
        lines.append(f"    {safe(name)}: {counts['regions']} regions replaced in "
                     f"{counts['frames_examined']} frames examined")
    for p in redaction["passes"]:
        detectors = ", ".join(f"{safe(d['class'])} {safe(d['name'])} {safe(d['version'])} "
                              f"@{d['threshold']}" for d in p["detectors"])
        lines.append(f"    pass {safe(p['time_utc'])}: {safe(p['method'])}, margin "
                     f"{p['margin']}, {detectors}")
    return lines


def register(app: typer.Typer) -> None:
    app.command("info")(info_command)
