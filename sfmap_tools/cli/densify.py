"""``sfmap densify``: dense depth, with per-cell uncertainty, for a map's posed frames."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import echo, print_json, progress_bar, refuse_output, spacing_line
from .options import JSON, OVERWRITE


def densify_command(
    source: Annotated[Path, typer.Argument(help="Map whose frames get dense depth.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Map to write.")],
    views: Annotated[int, typer.Option(help="Posed neighbours each frame is matched with.",
                                       min=1, max=8)] = 4,
    min_zncc: Annotated[float, typer.Option(help="Correlation (0..1) a depth needs in the "
                                                 "fused and in each agreeing view.",
                                            min=0.0, max=1.0)] = 0.6,
    max_sigma: Annotated[float, typer.Option(help="Drop cells whose relative depth "
                                                  "uncertainty exceeds this.", min=0.001)]
    = 0.08,
    confirming: Annotated[int | None, typer.Option(
        help="Neighbours whose own depth must agree with a pixel's (the geometric "
             "consistency check); 1 keeps more cells, with more outliers. Default: 1 for a "
             "photo set (frames 5 degrees or more from their nearest), else 2 "
             "(docs/densify.md).", min=1, max=8, show_default=False)] = None,
    max_plane_step: Annotated[float, typer.Option(
        help="Longest step (working pixels) between two depth planes for the median pixel: "
             "where 128 planes would lie further apart (wide baselines between large "
             "photos), the frame is swept at a lower resolution, not below 320 px; a large "
             "value keeps the grid's resolution (docs/densify.md).", min=0.5)] = 2.0,
    fill_views: Annotated[int, typer.Option(
        help="Neighbours whose depth cells may fill the cells a frame's own sweep left "
             "empty, each fill confirmed by the frame's image; 0 skips this second pass "
             "(docs/densify.md).", min=0, max=64)] = 16,
    grow_rounds: Annotated[int, typer.Option(
        help="Rounds in which that pass grows the cells with a depth into the empty cells "
             "beside them, where two neighbours' images confirm the depth (one cell a "
             "round); 0 fills from the neighbours' cells only.", min=0, max=32)] = 4,
    overwrite: OVERWRITE = False,
    json_output: JSON = False,
) -> None:
    """Estimate dense depth for every frame from its posed neighbours (plane sweep with
    cross-view consistency) and write the map with it and each cell's relative uncertainty.
    The map's own depth (e.g. COLMAP's sparse points) bounds each frame's depth range and
    fills cells the sweep leaves invalid; a frame the sweep fails on keeps its depth. A
    second pass fills cells still empty from the neighbours' where the frame's image
    confirms them, then grows the frame's cells into the empty ones beside them where two
    neighbours' images confirm the depth.

    Example: sfmap densify colmap-import.sfmap.h5 -o colmap-dense.sfmap.h5
    (a photo set gets one confirming neighbour by itself; --confirming 2 keeps two)
    """
    from dataclasses import replace

    from sfmap_format import open_map
    from sfmap_tools.depth.densify import DensifySettings, densify_map

    refuse_output(output, overwrite, source)
    defaults = DensifySettings()
    if confirming is not None:
        defaults = replace(defaults, min_confirming=confirming, photo_set_confirming=None)
    settings = replace(defaults, views=views, max_plane_step_px=max_plane_step,
                       fill=replace(defaults.fill, views=fill_views, grow_rounds=grow_rounds),
                       sweep=replace(defaults.sweep, min_zncc=min_zncc, max_sigma=max_sigma))
    with open_map(source) as sfmap:
        total = len(sfmap)
    passes = 2 if fill_views else 1
    with progress_bar("densifying", total * passes, enabled=not json_output) as advance:
        summary = densify_map(source, output, settings=settings, overwrite=overwrite,
                              progress=advance)
    if json_output:
        print_json(summary.to_dict())
        return
    echo(f"{output}: {summary.frames_densified} of {summary.frames} frames densified in "
         f"{summary.seconds:.1f} s ({summary.seconds / max(summary.frames, 1):.2f} s per "
         f"frame); valid cells {summary.valid_fraction_before:.1%} -> "
         f"{summary.valid_fraction_after:.1%} ({summary.filled_fraction:.1%} of the cells "
         f"filled in the second pass, {summary.grown_fraction:.1%} grown from the frame's "
         f"own)")
    if summary.neighbour_angle_deg is not None:
        echo("  " + spacing_line(summary.neighbour_angle_deg, summary.photo_set,
                                 summary.min_confirming))
    for reason, count in summary.without_depth.most_common():
        echo(f"  {count} frames kept their depth: {reason}", err=True)


def register(app: typer.Typer) -> None:
    app.command("densify")(densify_command)
