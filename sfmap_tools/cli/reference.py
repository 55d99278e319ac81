"""The command reference (docs/cli.md) rendered from the typer app itself, so that the
document cannot drift from the commands: ``python -m sfmap_tools.cli.reference`` rewrites the
generated part of docs/cli.md, and a test checks that it is current."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import typer

from sfmap_format.writer import write_atomically

#: docs/cli.md's generated part lies between these lines.
BEGIN = "<!-- BEGIN GENERATED: python -m sfmap_tools.cli.reference -->"
END = "<!-- END GENERATED -->"
DOCUMENT = Path(__file__).resolve().parents[2] / "docs" / "cli.md"


# Typer carries its own copy of click, so commands and parameters are read by their
# attributes (``commands``, ``opts``, ``help``), not by click's classes.

def _commands(group: Any, prefix: str) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for name in sorted(group.commands):
        command = group.commands[name]
        if hasattr(command, "commands"):
            out += _commands(command, f"{prefix} {name}")
        else:
            out.append((f"{prefix} {name}", command))
    return out


def _argument(param: Any) -> str:
    """An argument as a usage line shows it: ``PATH``, ``[OUT]``, ``INPUTS...``."""
    text = param.name.upper() + ("..." if param.nargs == -1 else "")
    return text if param.required else f"[{text}]"


def _option_row(param: Any) -> str:
    argument = param.param_type_name == "argument"
    names = f"`{param.name.upper()}`" if argument else ", ".join(
        f"`{o}`" for o in [*param.opts, *param.secondary_opts])
    help_text = " ".join((getattr(param, "help", None) or "").split())
    default = param.default
    shown = "" if default in (None, False, (), []) or callable(default) else \
        f" (default: `{default}`)"
    required = " **required**" if param.required and not argument else ""
    return f"| {names} | {help_text}{shown}{required} |".replace("\n", " ")


def render() -> str:
    """Markdown of every command: usage, help text and a table of its arguments and options."""
    from .app import app

    parts = []
    for name, command in _commands(typer.main.get_command(app), "sfmap"):
        usage = " ".join(["[OPTIONS]"] + [_argument(p) for p in command.params
                                            if p.param_type_name == "argument"])
        text = (command.help or "").strip().replace("\b\n", "")
        rows = [_option_row(p) for p in command.params if p.name != "help"]
        parts.append(f"### `{name}`\n\n```\n{name} {usage}\n```\n\n{text}\n\n"
                     "| argument / option | meaning |\n| --- | --- |\n" + "\n".join(rows))
    return "\n\n".join(parts) + "\n"


def current(document: str) -> str:
    """``document`` with its generated part replaced by :func:`render`'s output."""
    head, _, rest = document.partition(BEGIN)
    _, _, tail = rest.partition(END)
    return f"{head}{BEGIN}\n\n{render()}\n{END}{tail}"


def main() -> None:
    text = DOCUMENT.read_text("utf-8")
    if BEGIN not in text or END not in text:
        sys.exit(f"{DOCUMENT}: the markers {BEGIN!r} and {END!r} are missing")
    write_atomically(DOCUMENT, current(text).encode("utf-8"), overwrite=True)


if __name__ == "__main__":
    main()
