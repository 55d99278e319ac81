"""``sfmap validate``: check a map file (or a tile-set manifest) against the spec."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import echo, print_json, progress_bar, safe, stderr
from .options import JSON


def validate_command(
    path: Annotated[Path, typer.Argument(help="Map file (.sfmap.h5 / .sfmap.zip) or tile-set "
                                              "manifest (.json).")],
    json_output: JSON = False,
    quick: Annotated[bool, typer.Option(help="Skip decoding and hashing every image and "
                                             "depth blob.")] = False,
) -> None:
    """Validate PATH. Exit 0 valid, 1 invalid, 2 unreadable or not an sfmap file.

    Example: sfmap validate city.sfmap.h5 --json
    """
    from sfmap_format import validate
    from sfmap_format.tiles import is_tileset_path, validate_tileset

    tileset = is_tileset_path(path)
    with progress_bar("checking tiles" if tileset else "checking blobs", None,
                      enabled=not json_output and (tileset or not quick)) as bar:
        last = [0]

        def advance(done: int, total: int) -> None:
            bar(done - last[0])
            last[0] = done

        report = validate_tileset(path, progress=advance) if tileset else validate(
            path, check_blobs=not quick, progress=advance)
    if json_output:
        print_json(report.to_dict())
    else:
        for finding in report.findings:
            colour = "red" if finding.level == "error" else "yellow"
            stderr.print(f"[{colour}]{finding.level}[/] {safe(finding.requirement)} "
                         f"{safe(finding.location)}: {safe(finding.message)}", highlight=False)
        status = "valid" if report.valid else ("unreadable" if not report.readable else "INVALID")
        frames = "" if report.frame_count is None else f", {report.frame_count} frames"
        echo(f"{path}: {status} ({len(report.errors)} errors, {len(report.warnings)} "
                   f"warnings{frames})")
        if report.redacted_frames:
            echo("  redaction: " + ", ".join(f"{safe(name)} examined in {count} frames"
                                             for name, count in report.redacted_frames.items()))
    raise typer.Exit(report.exit_code)


def register(app: typer.Typer) -> None:
    app.command("validate")(validate_command)
