"""``sfmap plot``: draw a map's frames by session with view directions."""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path
from typing import Annotated

import typer

from .common import echo, refuse_output
from .options import OVERWRITE


def plot_command(
    path: Annotated[Path, typer.Argument(help="Map file.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="PNG to write.")],
    compare: Annotated[Path | None, typer.Option(help="A second map drawn beside the first.")]
    = None,
    geographic: Annotated[bool, typer.Option(help="Latitude/longitude axes instead of ENU "
                                                  "metres.")] = False,
    arrow: Annotated[float | None, typer.Option(help="View-direction arrow length, metres "
                                                     "(default 4; on a map of unknown scale "
                                                     "map units, default 5 % of its "
                                                     "extent).", min=0)] = None,
    overwrite: OVERWRITE = False,
) -> None:
    """Plot the frames of a map in ENU (or on lat/lon axes), coloured by session, with their
    view directions; --compare draws a second map side by side.

    Example: sfmap plot city.sfmap.h5 --compare city-sparse.sfmap.h5 -o city.png
    """
    from sfmap_format import open_map
    from sfmap_tools.evaluate.plots import plot_maps

    refuse_output(output, overwrite)
    with ExitStack() as stack:
        maps = [stack.enter_context(open_map(p)) for p in [path, *([compare] if compare else [])]]
        written = plot_maps(maps, output, geographic=geographic, arrow_m=arrow,
                            overwrite=overwrite)
    echo(str(written))


def register(app: typer.Typer) -> None:
    app.command("plot")(plot_command)
