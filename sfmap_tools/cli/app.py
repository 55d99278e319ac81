"""Entry point of the ``sfmap`` command: registers the commands and maps errors to exit codes."""

from __future__ import annotations

import os
import signal

import typer

from . import (
    build,
    convert,
    densify,
    describe,
    evaluate,
    export,
    extract,
    frames,
    georef,
    info,
    localize,
    merge,
    models,
    plot,
    query,
    recode,
    retrieve,
    synth,
    tile,
    validate,
)
from .common import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_USAGE, print_error, stderr

app = typer.Typer(
    name="sfmap",
    help="Build, check, inspect and use sfmap visual geo-localization maps.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
for module in (synth, build, georef, densify, describe, retrieve, models, merge, localize,
               evaluate, validate, info, query, recode, plot, export, convert, frames,
               extract, tile):
    module.register(app)


def main() -> None:
    """Run the CLI; expected failures print one line on stderr, never a traceback."""
    from sfmap_format import MapNotFoundError, NotAnSfmapFileError, SfmapError, TargetExistsError

    signal.signal(signal.SIGTERM, _terminated)
    if os.environ.get("SFMAP_DEBUG"):
        app()
        return
    try:
        app()
    except (MapNotFoundError, NotAnSfmapFileError, TargetExistsError) as exc:
        print_error(exc)
        raise SystemExit(EXIT_USAGE) from None
    except (SfmapError, ValueError, OSError) as exc:
        print_error(exc)
        raise SystemExit(EXIT_FAILURE) from None
    except KeyboardInterrupt:
        stderr.print("[bold red]interrupted[/]; no output was left behind")
        raise SystemExit(EXIT_INTERRUPTED) from None


#: Exit status after SIGTERM (128 + 15, the shell's convention).
EXIT_TERMINATED = 143


def _terminated(signum: int, frame: object) -> None:
    """SIGTERM unwinds like an exception, so every writer removes its temporary file."""
    raise SystemExit(EXIT_TERMINATED)


if __name__ == "__main__":
    main()
