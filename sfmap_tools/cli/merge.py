"""``sfmap sparsify`` and ``sfmap merge``: co-visibility selection with update policies."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from .common import (
    EXIT_FAILURE,
    EXIT_USAGE,
    echo,
    fail,
    parse_triple,
    print_json,
    progress_bar,
    refuse_output,
)

XI = Annotated[float, typer.Option(help="Co-visibility threshold: a frame co-visible at or "
                                        "above this with a map frame is not added.",
                                   min=0.0, max=1.0)]
POLICY = Annotated[str, typer.Option(help="incremental, freshness, or score:NAME[:max|:min].")]
RADIUS = Annotated[float, typer.Option(help="Neighbour search radius, metres.", min=0.1)]
GATE = Annotated[float, typer.Option(help="Heading gate, degrees between optical axes "
                                          "(0: none).", min=0.0, max=180.0)]
DENOMINATOR = Annotated[str, typer.Option(help="Co-visibility denominator: all grid cells "
                                               "(the paper) or valid cells only.")]
OCCLUSION = Annotated[float | None, typer.Option(help="Also require the target's own depth "
                                                      "not to be nearer (z-buffer, relative "
                                                      "tolerance, e.g. 0.1).")]
OVERWRITE = Annotated[bool, typer.Option(help="Replace OUTPUT if it exists.")]
MAX_SIDE = Annotated[int | None, typer.Option(help="Store images with this longest side, "
                                                   "pixels (never up), as sfmap recode.",
                                              min=16)]
QUALITY = Annotated[int | None, typer.Option(help="JPEG quality of re-encoded images.", min=1,
                                             max=100)]
GREY = Annotated[bool, typer.Option(help="Store greyscale images.")]
FOR_DEVICES = Annotated[bool, typer.Option("--for-devices", help="Images as sfmap recode "
                                                                 "--for-devices (512 px, q40).")]
JSON = Annotated[bool, typer.Option("--json", help="Print the counts as JSON.")]


def _images(max_side: int | None, quality: int | None, grey: bool, for_devices: bool) -> Any:
    """The ``RecodeOptions`` of the image options, or None when none is given."""
    from sfmap_tools.recode import RecodeOptions

    if for_devices:
        preset = RecodeOptions.for_devices()
        max_side, quality = max_side or preset.max_side, quality or preset.quality
    if max_side is None and quality is None and not grey:
        return None
    return RecodeOptions(max_side=max_side, quality=quality, grey=grey)


def _run(inputs: list[Path], output: Path, operation: str, overwrite: bool, json_output: bool,
         **options: Any) -> None:
    from sfmap_tools.merge import MergeError, merge_maps
    from sfmap_tools.policies import parse_policy

    try:
        parse_policy(options["policy"])
    except ValueError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    refuse_output(output, overwrite)
    if options.get("denominator") not in ("all", "valid"):
        raise fail("--denominator must be 'all' or 'valid'", EXIT_USAGE)
    if options.get("heading_gate_deg") == 0:
        options["heading_gate_deg"] = None
    try:
        with progress_bar(f"{operation}: selecting frames", None,
                          enabled=not json_output) as advance:
            result = merge_maps(inputs, output, overwrite=overwrite, operation=operation,
                                progress=advance, **options)
    except MergeError as exc:
        raise fail(str(exc), EXIT_FAILURE) from None
    report = result.to_dict()
    if json_output:
        print_json(report)
        return
    for warning in result.warnings:
        echo(f"warning: {warning}", err=True)
    echo(f"{output}: {result.frames_in} frames in, {result.frames_out} out "
               f"({result.pair_checks} co-visibility checks, {result.seconds:.1f} s)")
    for session, counts in report["sessions"].items():
        echo(f"  {session}: in {counts['frames_in']}, added {counts['added']}, replaced "
                   f"{counts['replaced']}, discarded {counts['discarded']}, kept "
                   f"{counts['kept']}")
    before, after = report["mb_per_km_before"], report["mb_per_km_after"]
    echo(f"  storage {result.storage_before_bytes / 1e6:.2f} MB -> "
               f"{result.storage_after_bytes / 1e6:.2f} MB; road {result.road_km_before:.3f} km "
               f"-> {result.road_km_after:.3f} km; MB/km "
               f"{'n/a' if before is None else f'{before:.2f}'} -> "
               f"{'n/a' if after is None else f'{after:.2f}'}")


def sparsify_command(
    source: Annotated[Path, typer.Argument(help="Map to sparsify.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Sparse map to write.")],
    xi: XI = 0.4, policy: POLICY = "incremental", radius: RADIUS = 20.0, heading_gate: GATE = 90.0,
    denominator: DENOMINATOR = "all", occlusion: OCCLUSION = None,
    max_side: MAX_SIDE = None, quality: QUALITY = None, grey: GREY = False,
    for_devices: FOR_DEVICES = False,
    overwrite: OVERWRITE = False, json_output: JSON = False,
) -> None:
    """Keep a sparse subset of a map's frames by co-visibility (SF-Loc): a frame joins unless
    it is co-visible at or above XI with a kept frame. Prints frames in, added, replaced and
    discarded per session, storage and MB per km before and after.

    Example: sfmap sparsify drive.sfmap.h5 --xi 0.4 -o drive-sparse.sfmap.h5
    """
    _run([source], output, "sparsify", overwrite, json_output, xi=xi, policy=policy,
         radius_m=radius, heading_gate_deg=heading_gate, denominator=denominator,
         occlusion_tolerance=occlusion, images=_images(max_side, quality, grey, for_devices))


def merge_command(
    inputs: Annotated[list[Path], typer.Argument(help="Maps to merge, in order (the first is "
                                                      "the base map).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Merged map to write.")],
    xi: XI = 0.4, policy: POLICY = "incremental", radius: RADIUS = 20.0, heading_gate: GATE = 90.0,
    denominator: DENOMINATOR = "all", occlusion: OCCLUSION = None,
    datum: Annotated[str | None, typer.Option(help="LAT,LON,H of the output ENU origin "
                                                   "(default: the first input's).")] = None,
    require_descriptors: Annotated[list[str] | None, typer.Option(
        help="Refuse unless every input has this descriptor set from the same model.")] = None,
    max_side: MAX_SIDE = None, quality: QUALITY = None, grey: GREY = False,
    for_devices: FOR_DEVICES = False,
    overwrite: OVERWRITE = False, json_output: JSON = False,
) -> None:
    """Merge multi-session maps: frames of later inputs are added where they show new views,
    replace co-visible frames when the policy scores them higher (freshness: newer sessions
    win), else are discarded. Poses are re-expressed in the output datum exactly.

    Example: sfmap merge base.sfmap.h5 drive2.sfmap.h5 --policy freshness -o city.sfmap.h5
    """
    from sfmap_format import Datum

    out_datum = None
    if datum is not None:
        lat, lon, h = parse_triple(datum, "--datum", "LAT,LON,H in degrees and metres")
        out_datum = Datum(origin_lat_deg=lat, origin_lon_deg=lon, origin_height_m=h)
    _run(inputs, output, "merge", overwrite, json_output, xi=xi, policy=policy,
         radius_m=radius, heading_gate_deg=heading_gate, denominator=denominator,
         occlusion_tolerance=occlusion, datum=out_datum,
         require_descriptors=require_descriptors or [],
         images=_images(max_side, quality, grey, for_devices))


def register(app: typer.Typer) -> None:
    app.command("sparsify")(sparsify_command)
    app.command("merge")(merge_command)
