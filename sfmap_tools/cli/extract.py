"""``sfmap extract``: write one frame's image and depth to files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_USAGE, echo, fail, print_json
from .options import JSON


def extract_command(
    path: Annotated[Path, typer.Argument(help="Map file.")],
    frame_id: Annotated[str, typer.Argument(help="Frame id (see `sfmap frames`).")],
    output: Annotated[Path, typer.Option("-o", "--output",
                                         help="Folder to write into.")] = Path("."),
    json_output: JSON = False,
    overwrite: Annotated[bool, typer.Option(help="Replace files already in the folder.")] = False,
) -> None:
    """Write FRAME_ID's JPEG (as stored), a depth picture and the raw 16-bit depth PNG.

    Example: sfmap extract city.sfmap.h5 s1-000042 -o frames/
    """
    from sfmap_format import open_map
    from sfmap_tools.query.extract import extract_frame

    with open_map(path) as sfmap:
        try:
            sfmap.index_of(frame_id)
        except KeyError:
            raise fail(f"{path}: no frame with id {frame_id!r}", EXIT_USAGE) from None
        written = extract_frame(sfmap, frame_id, output, overwrite=overwrite)
    if json_output:
        print_json({"written": [str(p) for p in written]})
    else:
        for written_path in written:
            echo(f"wrote {written_path}")


def register(app: typer.Typer) -> None:
    app.command("extract")(extract_command)
