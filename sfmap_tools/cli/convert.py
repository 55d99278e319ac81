"""``sfmap convert``: lossless HDF5 <-> zip re-encoding."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_USAGE, echo, fail, progress_bar


def convert_command(
    source: Annotated[Path, typer.Argument(help="Input map file.")],
    target: Annotated[Path, typer.Argument(help="Output map file; .sfmap.h5 or .sfmap.zip "
                                                "picks the encoding.")],
    overwrite: Annotated[bool, typer.Option(help="Replace TARGET if it exists.")] = False,
) -> None:
    """Re-encode SOURCE as TARGET: blobs byte-identical, metadata equal, same map id.

    Example: sfmap convert city.sfmap.h5 city.sfmap.zip
    """
    from sfmap_format import open_map
    from sfmap_format.convert import convert
    from sfmap_format.writer import encoding_for_path

    try:
        encoding_for_path(target)
    except ValueError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    if target.exists() and not overwrite:
        raise fail(f"{target}: output exists; pass --overwrite to replace it", EXIT_USAGE)
    with open_map(source) as sfmap:
        total = len(sfmap)
    with progress_bar("converting", total) as advance:
        convert(source, target, overwrite=overwrite, progress=advance)
    echo(f"wrote {target} ({total} frames)")


def register(app: typer.Typer) -> None:
    app.command("convert")(convert_command)
