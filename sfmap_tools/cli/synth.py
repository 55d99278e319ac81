"""``sfmap synth``: generate a synthetic multi-session street in the generic import layout."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_USAGE, echo, fail, print_json, progress_bar
from .options import JSON, OVERWRITE


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise typer.BadParameter("expected WIDTHxHEIGHT, e.g. 512x384",
                                 param_hint="--size") from None
    if width < 32 or height < 32:
        raise typer.BadParameter("images must be at least 32x32", param_hint="--size")
    return width, height


def synth_command(
    output: Annotated[Path, typer.Argument(help="Folder to create (one sub-folder per session).")],
    length: Annotated[float, typer.Option(help="Route length of each session, metres.", min=20)]
    = 1000.0,
    sessions: Annotated[int, typer.Option(help="Number of sessions.", min=1, max=26)] = 2,
    rate: Annotated[float, typer.Option(help="Frame rate, Hz.", min=0.1)] = 5.0,
    speed: Annotated[float, typer.Option(help="Driving speed, m/s.", min=0.5)] = 8.0,
    size: Annotated[str, typer.Option(help="Image size WIDTHxHEIGHT.")] = "512x384",
    seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same scene.")]
    = 0,
    overlap_shift: Annotated[float, typer.Option(help="Session k starts k x this x length "
                                                      "along the road.", min=0.0, max=1.0)]
    = 0.35,
    textures: Annotated[Path | None, typer.Option(help="Folder of photos to texture walls with "
                                                       "(e.g. ../shared/data/kitti).")] = None,
    overwrite: OVERWRITE = False,
    json_output: JSON = False,
) -> None:
    """Render a procedural street driven by several sessions (other lane, sun, exposure and
    moved cars each), with exact depth, drifting odometry, noisy GNSS and ground truth;
    each session folder is ready for `sfmap build`.

    Example: sfmap synth scene --length 500 --sessions 2 && sfmap build scene/session-a
    --georef -o a.sfmap.h5
    """
    from sfmap_tools.synth import SynthConfig, generate

    if output.exists() and not overwrite:
        raise fail(f"{output}: output exists; pass --overwrite to replace it", EXIT_USAGE)
    if textures is not None and not textures.is_dir():
        raise fail(f"{textures}: texture folder not found", EXIT_USAGE)
    width, height = _size(size)
    config = SynthConfig(length_m=length, sessions=sessions, rate_hz=rate, speed_mps=speed,
                         width=width, height=height, seed=seed, overlap_shift=overlap_shift,
                         textures=str(textures) if textures else None)
    with progress_bar("rendering", None, enabled=not json_output) as advance:
        scene = generate(output, config, overwrite=overwrite,
                         progress=lambda done, total: advance(1))
    if json_output:
        print_json(scene)
        return
    for session in scene["sessions"]:
        echo(f"{session['folder']}: {session['frames']} frames, route "
                   f"{session['extra']['route_start_m']:.0f}-{session['extra']['route_end_m']:.0f}"
                   f" m, {session['extra']['gnss_outliers']} GNSS outliers")


def register(app: typer.Typer) -> None:
    app.command("synth")(synth_command)
