"""Shared CLI pieces: exit codes, output helpers, progress bars and error reporting."""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

#: Exit codes, documented in the README: success, failure (invalid content or a failed
#: operation), usage error (bad options, a missing input or a file that is not a map).
EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

stderr = Console(stderr=True, soft_wrap=True)


def print_json(data: Any) -> None:
    """Machine-readable output: one strict JSON document on stdout (NaN and infinity: null)."""
    sys.stdout.write(strict_json(data, indent=2) + "\n")


def strict_json(data: Any, indent: int | None = None) -> str:
    """JSON that every parser accepts: numpy values converted, NaN and infinities as null."""
    return json.dumps(_finite(data), indent=indent, allow_nan=False)


def _finite(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if value is None or isinstance(value, (str, int, bool)):
        return value
    raise TypeError(f"cannot serialise {type(value).__name__}")


_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069]")


def safe(text: object) -> str:
    """Text from a file or a user, made harmless for the terminal: control characters (escape
    sequences, newlines that could fake an ``error:`` line, bidi overrides) shown as
    ``\\xNN`` and rich markup escaped. Use it for every printed user-controlled string."""
    return escape(_visible(str(text)))


def _visible(text: str) -> str:
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}" if ord(m.group()) < 256
                        else f"\\u{ord(m.group()):04x}", text)


#: Leading characters that make a spreadsheet evaluate a cell (OWASP CSV injection).
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_cell(value: Any) -> Any:
    """A CSV cell that no spreadsheet runs: text starting with = + - @ tab or CR gets a
    leading apostrophe (numbers are left as numbers)."""
    if isinstance(value, str) and value.startswith(_FORMULA_START):
        return "'" + value
    return value


def parse_triple(text: str, option: str, meaning: str) -> tuple[float, float, float]:
    """Three comma-separated finite numbers, or a usage error naming the option."""
    try:
        a, b, c = (float(v) for v in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"expected {meaning}", param_hint=option) from None
    if not all(math.isfinite(v) for v in (a, b, c)):
        raise typer.BadParameter(f"expected {meaning} as finite numbers", param_hint=option)
    return a, b, c


def fail(message: str, code: int = EXIT_FAILURE) -> typer.Exit:
    """Print ``error: message`` on stderr (one line, made :func:`safe`) and return the Exit
    to raise."""
    print_error(message)
    return typer.Exit(code)


def refuse_output(output: Path | None, overwrite: bool, source: Path | None = None) -> None:
    """Usage errors (exit 2) before any work: ``output`` is ``source`` itself, or exists
    without ``overwrite``. A None output (an optional one not given) passes."""
    if output is None:
        return
    if source is not None:
        from sfmap_format.convert import refuse_same_file

        try:
            refuse_same_file(source, output)
        except ValueError as exc:
            raise fail(str(exc), EXIT_USAGE) from None
    if output.exists() and not overwrite:
        raise fail(f"{output}: output exists; pass --overwrite to replace it", EXIT_USAGE)


def echo(text: object, err: bool = False) -> None:
    """One line of human output (stdout, or stderr with ``err``); control characters in it
    (from file or user strings) are shown escaped, never sent to the terminal."""
    typer.echo(_visible(str(text)), err=err)


def report(result: Any, json_output: bool, summary: Callable[[Any], Iterable[str]]) -> None:
    """How a command that made something ends: with ``--json`` the result (its ``to_dict()``,
    or the dict itself) as one JSON document on stdout; else its warnings on stderr, then the
    human summary, ``summary(result)``, a line at a time on stdout."""
    data = result.to_dict() if hasattr(result, "to_dict") else result
    if json_output:
        print_json(data)
        return
    warnings = getattr(result, "warnings", None)
    for warning in data.get("warnings", ()) if warnings is None else warnings:
        echo(f"warning: {warning}", err=True)
    for line in summary(result):
        echo(line)


def spacing_line(neighbour_angle_deg: float, photo_set: bool, min_confirming: int) -> str:
    """How far apart a map's frames look, and how many neighbours had to confirm a depth
    (``sfmap densify``, ``sfmap build --depth posed``)."""
    kind = "a photo set" if photo_set else "a sequence"
    return (f"{kind} (frames {neighbour_angle_deg:.1f} degrees from their nearest): "
            f"{min_confirming} confirming neighbour(s)")


def print_error(message: object) -> None:
    """One ``error:`` line on stderr; the message cannot inject markup or control codes."""
    stderr.print(f"[bold red]error:[/] {safe(message)}", highlight=False)


@contextmanager
def progress_bar(description: str, total: int | None, enabled: bool = True) -> Iterator[Any]:
    """A rich progress bar on stderr; yields ``advance(n)``. Silent when not enabled."""
    if not enabled:
        yield lambda n=1: None
        return
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), console=stderr, transient=True) as progress:
        task = progress.add_task(description, total=total)
        yield lambda n=1: progress.advance(task, n)
