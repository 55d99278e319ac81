"""The documents that describe the commands are checked against the commands themselves."""

from __future__ import annotations

import re
from pathlib import Path

import typer

from sfmap_tools.cli import reference
from sfmap_tools.cli.app import app

REPO = Path(__file__).resolve().parents[1]


def test_the_command_reference_is_generated_from_the_current_commands() -> None:
    text = reference.DOCUMENT.read_text("utf-8")
    assert text == reference.current(text), \
        "docs/cli.md is stale: run python -m sfmap_tools.cli.reference"


def test_the_readme_lists_every_command_and_fits_two_screens() -> None:
    readme = (REPO / "README.md").read_text("utf-8")
    listed = set(re.findall(r"`sfmap ([a-z]+)`", readme))
    commands = set(typer.main.get_command(app).commands)
    assert commands <= listed, f"README lacks {sorted(commands - listed)}"
    assert listed <= commands, f"README names commands that do not exist: {listed - commands}"
    assert len(readme.encode("utf-8")) < 8 * 1024


def test_every_relative_link_in_the_docs_leads_to_a_file() -> None:
    for document in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", document.read_text("utf-8")):
            if target.startswith(("http://", "https://")):
                continue
            assert (document.parent / target).exists(), f"{document.name}: {target}"
