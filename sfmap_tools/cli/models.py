"""``sfmap models``: register and list ONNX descriptor models."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_FAILURE, fail, print_json

models_app = typer.Typer(help="Register and list ONNX global-descriptor models (see "
                              "sfmap_tools/models.py for the card format).",
                         no_args_is_help=True)
DIRECTORY = Annotated[Path | None, typer.Option("--dir", help="Model folder (default: "
                                                             "$SFMAP_MODEL_DIR or "
                                                             "~/.cache/sfmap/models).")]


@models_app.command("add")
def add_command(
    model: Annotated[Path, typer.Argument(help="The .onnx file.")],
    card: Annotated[Path, typer.Option(help="Model card JSON (name, version, dim, input, "
                                            "output).")],
    directory: DIRECTORY = None,
    overwrite: Annotated[bool, typer.Option(help="Replace a registered model of the same name "
                                                 "and version.")] = False,
) -> None:
    """Check a model against its card (it must run and give dim values) and register it,
    with the file's SHA-256 as the card's weights digest.

    Example: sfmap models add eigenplaces.onnx --card eigenplaces.json
    """
    from sfmap_tools.models import ModelError, add_model

    try:
        entry = add_model(model, card, directory, overwrite)
    except ModelError as exc:
        raise fail(str(exc), EXIT_FAILURE) from None
    typer.echo(f"registered {entry.card.describe()} as {entry.path}")


@models_app.command("list")
def list_command(directory: DIRECTORY = None,
                 json_output: Annotated[bool, typer.Option("--json", help="Print as JSON.")]
                 = False) -> None:
    """List the registered models.

    Example: sfmap models list --json
    """
    from sfmap_tools.models import list_models, model_dir

    cards = list_models(directory)
    if json_output:
        print_json({"directory": str(model_dir(directory)), "models": cards})
        return
    typer.echo(f"{model_dir(directory)}: {len(cards)} model(s); built in: vlad-rootsift")
    for card in cards:
        typer.echo(f"  {card['name']} {card['version']}: {card['dim']}-D, input "
                   f"{card['input']['width']}x{card['input']['height']}, "
                   f"sha256 {card['weights_sha256'][:12]}")


def register(app: typer.Typer) -> None:
    app.add_typer(models_app, name="models")
