"""``sfmap eval``: localization metrics of one or more results tables."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from .common import EXIT_USAGE, echo, fail, parse_triple, print_json, refuse_output
from .options import JSON


def eval_command(
    results: Annotated[list[Path], typer.Argument(help="results.csv files of sfmap localize.")],
    gt: Annotated[Path, typer.Option(help="Ground-truth poses (camera-to-world).")],
    gt_format: Annotated[str, typer.Option(help="tum, kitti, 7scenes (a sequence folder of "
                                                "frame-*.pose.txt), or an importer format "
                                                "reading a source folder (generic, colmap, "
                                                "kapture, ...).")]
    = "tum",
    match_by: Annotated[str, typer.Option(help="Associate rows to ground truth by time, by "
                                               "image name (importer formats, 7scenes, kitti: "
                                               "row n is 00000n), or auto: by name when both "
                                               "sides have names and time pairs other images "
                                               "(warned), else by time.")] = "auto",
    gt_times: Annotated[Path | None, typer.Option(help="KITTI: times file (default: times.txt "
                                                      "beside the poses, else 10 Hz).")] = None,
    gt_origin: Annotated[str | None, typer.Option(help="LAT,LON,H of the ground truth's ENU "
                                                       "origin (geo-referenced maps).")] = None,
    map_path: Annotated[Path | None, typer.Option("--map", help="The map, for coarse recall "
                                                               "of the retrieved frames.")]
    = None,
    tolerance: Annotated[float, typer.Option(help="Time association tolerance, s.")] = 0.05,
    on_map: Annotated[float | None, typer.Option(help="Only queries whose truth is within this "
                                                      "many metres of a map frame (needs "
                                                      "--map).")] = None,
    three_d: Annotated[bool, typer.Option("--3d", help="3-D instead of horizontal error.")]
    = False,
    up: Annotated[str | None, typer.Option(help="X,Y,Z up axis of the ground truth's frame "
                                                "when it is not ENU (default: its cameras' mean "
                                                "up axis, else its principal plane).")] = None,
    plot: Annotated[Path | None, typer.Option(help="Write a PNG: error CDF, error along the "
                                                   "trajectory, availability bars.")] = None,
    unit_m: Annotated[float | None, typer.Option(help="Metres per map unit, for a map of "
                                                      "unknown scale (SfM, monocular SLAM): "
                                                      "without it errors stay in map units.",
                                                 min=1e-9)] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace the plot if it exists.")] = False,
    json_output: JSON
    = False,
) -> None:
    """Availability within 0.5 / 1 / 5 m, RMSE under 5 m, median and p95 error, heading
    error, statuses and (with --map) retrieval recall within 5 / 10 / 20 m, for each results
    table, associated to the ground truth by nearest time or image name (--match-by). On a
    map of unknown scale the same thresholds are in map units, unless --unit-m says how many
    metres one is.

    Example: sfmap eval results.csv --gt session-b/groundtruth.txt --gt-origin 30.5,114.3,30
    --map city.sfmap.h5 --plot cdf.png
    """
    from sfmap_format import open_map
    from sfmap_tools.evaluate.metrics import (
        MATCH_MODES,
        THRESHOLDS_M,
        evaluate_results,
        plot_evaluation,
        read_ground_truth,
        read_results,
    )

    if match_by not in MATCH_MODES:
        raise fail(f"--match-by must be one of {', '.join(MATCH_MODES)}", EXIT_USAGE)
    refuse_output(plot, overwrite)
    origin = (parse_triple(gt_origin, "--gt-origin", "LAT,LON,H") if gt_origin is not None
              else None)
    up_axis = parse_triple(up, "--up", "X,Y,Z") if up is not None else None
    truth = read_ground_truth(gt, gt_format, gt_times)
    tables = {str(p): read_results(p) for p in results}
    for warning in truth.warnings:
        echo(f"warning: {warning}", err=True)
    metrics: dict[str, dict[str, Any]] = {}
    sfmap = open_map(map_path) if map_path is not None else None
    try:
        for name, rows in tables.items():
            metrics[name] = evaluate_results(rows, truth, gt_origin=origin, sfmap=sfmap,
                                             tolerance_s=tolerance, three_d=three_d,
                                             on_map_m=on_map, match_by=match_by, up=up_axis,
                                             unit_m=unit_m)
    except ValueError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    finally:
        if sfmap is not None:
            sfmap.close()
    if plot is not None:
        plot_evaluation(metrics, plot, overwrite=overwrite)
    for name, m in metrics.items():
        if m["pairing_warning"]:
            echo(f"warning: {Path(name).name}: {m['pairing_warning']}", err=True)
    first = next(iter(metrics.values()))
    suffix = "m" if first["unit"] == "m" else "u"
    if json_output:
        print_json({name: {k: v for k, v in m.items() if k not in (f"error_{suffix}",
                                                                    "truth_xy")}
                    for name, m in metrics.items()})
        return
    if suffix == "u":
        echo("the map's scale is unknown: thresholds and errors in map units (u); give "
             "--unit-m for metres")
    header = (f"{'results':32} {'matched':>7} " + " ".join(f"{f'<{t:g}{suffix}':>6}"
                                                          for t in THRESHOLDS_M)
              + f" {f'RMSE<5{suffix}':>7} {'median':>7} {'p95':>7} {'ok':>5}"
              + (f"  R@5/10/20{suffix}" if map_path else ""))
    plane = first.get("horizontal_plane")
    echo("errors measured in 3-D" if plane is None else
         f"errors measured horizontally, plane from {plane['source']} (up {plane['up']})")
    echo(header)
    for name, m in metrics.items():
        a = m["availability"]
        line = (f"{Path(name).name[:32]:32} {m['matched']:7d} "
                + " ".join(f"{_f(a[f'{t:g}{suffix}']):>6}" for t in THRESHOLDS_M)
                + f" {_f(m[f'rmse_under_5{suffix}']):>7} {_f(m[f'median_{suffix}']):>7} "
                f"{_f(m[f'p95_{suffix}']):>7} {m['statuses'].get('ok', 0):5.2f}")
        if "recall" in m:
            line += "  " + "/".join(f"{v:.2f}" for v in m["recall"].values())
        echo(line)
        if m["unmatched"]:
            echo(f"  {m['unmatched']} rows had no ground truth within {tolerance} s")
        if m["off_map"]:
            echo(f"  {m['off_map']} rows left out: truth farther than {on_map} m from "
                 "the map")


def _f(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
