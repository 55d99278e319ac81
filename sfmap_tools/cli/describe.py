"""``sfmap describe``: add a global-descriptor set to a map."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_USAGE, fail, progress_bar, report
from .options import JSON, OVERWRITE


def describe_command(
    source: Annotated[Path, typer.Argument(help="Map to describe.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Map to write (with the set).")],
    model: Annotated[str, typer.Option(help="Descriptor model: vlad-rootsift (built in) or the "
                                            "name of a model registered with sfmap models add.")]
    = "vlad-rootsift",
    name: Annotated[str | None, typer.Option(help="Descriptor set name (default: the model's).")]
    = None,
    clusters: Annotated[int, typer.Option(help="VLAD codebook size.", min=2)] = 64,
    dim: Annotated[int, typer.Option(help="Descriptor dimension after PCA whitening (at most "
                                          "what the fit frames' VLADs span).", min=2)] = 32,
    fit_frames: Annotated[int, typer.Option(help="Frames (evenly spread) to fit the codebook "
                                                 "and PCA on.", min=3)] = 300,
    local: Annotated[str, typer.Option(help="VLAD input: dense (a RootSIFT grid; robust "
                                            "across seasons), keypoints (the SIFT features "
                                            "the localizer matches: no second pass per "
                                            "query), or a registered local-features model "
                                            "such as xfeat (then localize with --features "
                                            "xfeat).")]
    = "dense",
    like: Annotated[str | None, typer.Option(help="Describe with the VLAD set of this map or "
                                                  "tile set (its fitted parameters, not "
                                                  "fitted again), so the two can be merged "
                                                  "with the set kept.")] = None,
    overwrite: OVERWRITE = False,
    json_output: JSON = False,
) -> None:
    """Compute a global descriptor for every frame and write the map with the new descriptor
    set; the model's fitted parameters (VLAD codebook, PCA) are stored with it, so queries are
    described exactly as the map.

    Example: sfmap describe city.sfmap.h5 -o city-described.sfmap.h5 --dim 128
    (or --local xfeat after sfmap models export xfeat)

    Example: sfmap describe drive2.sfmap.h5 --like city.sfmap-tiles.json -o drive2-d.sfmap.h5
    (then sfmap merge city.sfmap-tiles.json drive2-d.sfmap.h5)
    """
    from sfmap_tools.describe.descriptor_sets import describe_map
    from sfmap_tools.describe.models import ModelError
    if output.exists() and not overwrite:
        raise fail(f"{output}: output exists; pass --overwrite to replace it", EXIT_USAGE)
    try:
        with progress_bar("describing", None, enabled=not json_output) as advance:
            summary = describe_map(source, output, model=model, name=name, clusters=clusters,
                                   dim=dim, fit_frames=fit_frames, local=local,
                                   like=like, overwrite=overwrite,
                                   progress=advance)
    except ModelError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    report(summary, json_output, lambda done: [
        f"{output}: {done['frames']} frames described with {done['model']['name']} "
        f"({done['model']['dim']}-D, fitted on {done['fit_frames']} frames) in "
        f"{done['seconds']:.1f} s as set {done['descriptor_set']!r}"])


def register(app: typer.Typer) -> None:
    app.command("describe")(describe_command)
