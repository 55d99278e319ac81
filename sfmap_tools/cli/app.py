"""Entry point of the ``sfmap`` command: registers the commands and maps errors to exit codes."""

from __future__ import annotations

import _thread
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

import typer
from typer.core import TyperGroup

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
    serve,
    synth,
    tile,
    validate,
)
from .common import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_USAGE, print_error, stderr


def exit_code(exc: BaseException) -> int | None:
    """The exit code of an expected failure (None: a bug, which keeps its traceback): 2 for
    a usage error (a missing or non-map input, an output in the way, a ToolUsageError),
    1 for every other sfmap error, ValueError or OSError."""
    from sfmap_format import MapNotFoundError, NotAnSfmapFileError, SfmapError, TargetExistsError
    from sfmap_tools.common.errors import ToolUsageError

    if isinstance(exc, (MapNotFoundError, NotAnSfmapFileError, TargetExistsError,
                        ToolUsageError)):
        return EXIT_USAGE
    if isinstance(exc, (SfmapError, ValueError, OSError)):
        return EXIT_FAILURE
    return None


class _Commands(TyperGroup):
    """The command group: an expected failure of any command is one ``error:`` line and its
    exit code (:func:`exit_code`), the same under the launcher and a test's CliRunner."""

    def invoke(self, ctx: typer.Context) -> object:
        try:
            return super().invoke(ctx)
        except Exception as exc:  # noqa: BLE001 - sorted by exit_code, the rest re-raised
            code = None if os.environ.get("SFMAP_DEBUG") else exit_code(exc)
            if code is None:
                raise
            print_error(exc)
            raise typer.Exit(code) from None


app = typer.Typer(
    cls=_Commands,
    name="sfmap",
    help="Build, check, inspect and use sfmap visual geo-localization maps.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
for module in (synth, build, georef, densify, describe, retrieve, models, merge, localize,
               evaluate, validate, info, query, recode, plot, export, convert, frames,
               extract, tile, serve):
    module.register(app)


def main() -> None:
    """Run the CLI; expected failures print one line on stderr, never a traceback."""
    signal.signal(signal.SIGTERM, _terminated)
    sys.unraisablehook = interrupt_again(sys.unraisablehook)
    if os.environ.get("SFMAP_DEBUG"):
        app()
        return
    try:
        app()  # expected failures: the command group (_Commands) prints them and exits
    except KeyboardInterrupt:
        stderr.print("[bold red]interrupted[/]; no output was left behind")
        raise SystemExit(EXIT_INTERRUPTED) from None


#: Exit status after SIGTERM (128 + 15, the shell's convention).
EXIT_TERMINATED = 143


def _terminated(signum: int, frame: object) -> None:
    """SIGTERM unwinds like an exception, so every writer removes its temporary file."""
    raise SystemExit(EXIT_TERMINATED)


def interrupt_again(previous: Callable[[Any], object]) -> Callable[[Any], None]:
    """An unraisable-exception hook that delivers a Ctrl-C again when it landed in a
    finaliser (a weakref callback or ``__del__`` run by the garbage collector): Python would
    print its traceback there and go on as if no Ctrl-C had come. Other exceptions go to
    ``previous``."""

    def hook(unraisable: Any) -> None:
        if issubclass(unraisable.exc_type, KeyboardInterrupt):
            # from another thread and a moment later: the main thread raises it at its next
            # check, which must fall after this hook has returned (raised in the hook, it would
            # be ignored too); a moment is 50 ms, more than the hook takes and less than a
            # person notices; a daemon, so that a process already ending is not held up
            timer = threading.Timer(0.05, _thread.interrupt_main)
            timer.daemon = True
            timer.start()
            return
        previous(unraisable)

    return hook


if __name__ == "__main__":
    main()
