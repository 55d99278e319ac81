"""``sfmap recode``: store a map's images smaller, in grey, in another codec or quality."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from .common import EXIT_USAGE, fail, progress_bar, refuse_output, report
from .options import CODEC, JSON, OVERWRITE, REDACT, REDACT_METHOD, redact_options


def recode_command(
    source: Annotated[Path, typer.Argument(help="Map to recode.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Map to write.")],
    max_side: Annotated[int | None, typer.Option(help="Longest image side, pixels (never "
                                                      "up).", min=16)] = None,
    image_width: Annotated[int | None, typer.Option(help="Image width, pixels (never up); "
                                                         "not with --max-side.", min=16)] = None,
    quality: Annotated[int | None, typer.Option(help="Quality of re-encoded images in their "
                                                     "codec (default jpeg 60, webp 75, avif "
                                                     "60).", min=1, max=100)] = None,
    grey: Annotated[bool, typer.Option(help="Store greyscale images.")] = False,
    codec: CODEC = None,
    depth_unit: Annotated[float | None, typer.Option(
        help="Requantise depth grids to this many metres per count (e.g. 0.05: smaller PNGs; "
             "depths under half a unit become invalid).", min=1e-6, max=1.0)] = None,
    depth_factor: Annotated[int | None, typer.Option(
        help="Merge depth cells in blocks of N x N (a grid 1/N^2 the size; blocks across a "
             "depth edge become invalid).", min=2, max=16)] = None,
    for_devices: Annotated[bool, typer.Option(
        "--for-devices", help="The storage curve's choice for maps shipped to devices: "
                              "longest side 512 at JPEG quality 40 (AVIF 40, WebP 60 with "
                              "--codec; --max-side / --image-width / --quality override it)."
    )] = False,
    redact: REDACT = None,
    redact_method: REDACT_METHOD = "blur",
    overwrite: OVERWRITE = False,
    json_output: JSON = False,
) -> None:
    """Write the map with its images resized (intrinsics scaled exactly), in grey, in another
    codec or at another quality; depth, descriptors and everything else stay byte for byte
    unless a --depth option asks otherwise.

    Example: sfmap recode drive.sfmap.h5 --for-devices -o drive-device.sfmap.h5

    Example (for readers before format 1.4): sfmap recode drive-avif.sfmap.h5 --codec jpeg
    -o drive-jpeg.sfmap.h5

    Example (a map to share): sfmap recode drive.sfmap.h5 --redact faces,plates -o
    drive-shared.sfmap.h5
    """
    from sfmap_format import open_map
    from sfmap_tools.common.recode import RecodeOptions, recode_map

    refuse_output(output, overwrite, source)
    try:
        options = RecodeOptions(max_side=max_side, width=image_width, quality=quality, grey=grey,
                                codec=codec, depth_unit_m=depth_unit, depth_factor=depth_factor,
                                redact=redact_options(redact, redact_method))
        if for_devices:
            options = options.with_device_defaults()
    except ValueError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    with open_map(source) as sfmap:
        total = len(sfmap)
    with progress_bar("recoding", total, enabled=not json_output) as advance:
        summary = recode_map(source, output, options, overwrite=overwrite, progress=advance)
    depth_changed = depth_unit is not None or depth_factor is not None
    report(summary, json_output, lambda done: [_summary_line(done, output, depth_changed)])


def _summary_line(summary: Any, output: Path, depth_changed: bool) -> str:
    before, after = summary.image_bytes_before, summary.image_bytes_after
    depth = (f"; depth bytes {summary.depth_bytes_before:,} -> {summary.depth_bytes_after:,}"
             if depth_changed else "")
    return (f"{output}: {summary.images_recoded} of {summary.frames} images recoded, image "
            f"bytes {before:,} -> {after:,} ({after / max(before, 1):.0%}); "
            + ", ".join(f"{k} {v}" for k, v in summary.cameras.items()) + depth
            + "".join(f"; {count} {name} redacted"
                      for name, count in summary.regions_redacted.items()))


def register(app: typer.Typer) -> None:
    app.command("recode")(recode_command)
