"""``sfmap sparsify`` and ``sfmap merge``: co-visibility selection with update policies, on one
map file or, tile by tile (optionally on Dask), on an ENU tile set."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from .common import (
    EXIT_USAGE,
    fail,
    parse_triple,
    progress_bar,
    refuse_output,
    report,
)
from .options import (
    CODEC,
    FOR_DEVICES,
    GREY,
    JSON,
    MAX_SIDE,
    OVERWRITE,
    QUALITY,
    REDACT,
    REDACT_METHOD,
    SCHEDULER,
    WORKERS,
    image_options,
)

XI = Annotated[float, typer.Option(help="Co-visibility threshold: a frame co-visible at or "
                                        "above this with a map frame is not added.",
                                   min=0.0, max=1.0)]
POLICY = Annotated[str, typer.Option(help="incremental, freshness, or score:NAME[:max|:min].")]
RADIUS = Annotated[float, typer.Option(help="Neighbour search radius, metres (map units on a "
                                                "map of unknown scale).", min=0.1)]
GATE = Annotated[float, typer.Option(help="Heading gate, degrees between optical axes "
                                          "(0: none).", min=0.0, max=180.0)]
DENOMINATOR = Annotated[str, typer.Option(help="Co-visibility denominator: all grid cells "
                                               "(the paper) or valid cells only.")]
OCCLUSION = Annotated[float | None, typer.Option(help="Also require the target's own depth "
                                                      "not to be nearer (z-buffer, relative "
                                                      "tolerance, e.g. 0.1).")]
WITHOUT_DEPTH = Annotated[str, typer.Option(help="Frames without depth, which can be "
                                                 "co-visible with nothing and give the "
                                                 "localizer no 3-D points: keep (all of them, "
                                                 "with a warning) or drop.")]
def _run(inputs: list[Path], output: Path | None, operation: str, overwrite: bool,
         json_output: bool, workers: int = 1, scheduler: str | None = None,
         **options: Any) -> None:
    from sfmap_format.tiles import is_tileset_path
    from sfmap_tools.curate.merge import WITHOUT_DEPTH, merge_maps
    from sfmap_tools.curate.policies import parse_policy

    try:
        parse_policy(options["policy"])
    except ValueError as exc:
        raise fail(str(exc), EXIT_USAGE) from None
    if options.get("denominator") not in ("all", "valid"):
        raise fail("--denominator must be 'all' or 'valid'", EXIT_USAGE)
    if options.get("without_depth") not in WITHOUT_DEPTH:
        raise fail(f"--without-depth must be one of {', '.join(WITHOUT_DEPTH)}", EXIT_USAGE)
    if options.get("heading_gate_deg") == 0:
        options["heading_gate_deg"] = None
    if is_tileset_path(inputs[0]):
        _run_tileset(inputs, output, operation, json_output, workers, scheduler, options)
        return
    if any(is_tileset_path(p) for p in inputs[1:]):
        raise fail("a tile set can only be the first input (the map that new maps are merged "
                   "into)", EXIT_USAGE)
    if output is None:
        raise fail("missing option -o / --output (the map to write)", EXIT_USAGE)
    refuse_output(output, overwrite)
    with progress_bar(f"{operation}: selecting frames", None,
                      enabled=not json_output) as advance:
        result = merge_maps(inputs, output, overwrite=overwrite, operation=operation,
                            progress=advance, **options)
    report(result, json_output, _merge_lines)


def _merge_lines(result: Any) -> Iterator[str]:
    done = result.to_dict()
    yield (f"{result.output}: {result.frames_in} frames in, {result.frames_out} out "
           f"({result.pair_checks} co-visibility checks, {result.seconds:.1f} s)")
    for session, counts in done["sessions"].items():
        yield (f"  {session}: in {counts['frames_in']}, added {counts['added']}, replaced "
               f"{counts['replaced']}, discarded {counts['discarded']}, kept "
               f"{counts['kept']}")
    storage = (f"  storage {result.storage_before_bytes / 1e6:.2f} MB -> "
               f"{result.storage_after_bytes / 1e6:.2f} MB")
    if not result.metric:
        yield (f"{storage}; road {done['road_map_units_before']:.3f} -> "
               f"{done['road_map_units_after']:.3f} map units (the map's scale is unknown: "
               "no km or MB/km)")
        return
    before, after = done["mb_per_km_before"], done["mb_per_km_after"]
    yield (f"{storage}; road {result.road_km_before:.3f} km -> {result.road_km_after:.3f} km; "
           f"MB/km {'n/a' if before is None else f'{before:.2f}'} -> "
           f"{'n/a' if after is None else f'{after:.2f}'}")


def _run_tileset(inputs: list[Path], output: Path | None, operation: str, json_output: bool,
                 workers: int, scheduler: str | None, options: dict[str, Any]) -> None:
    """Update a tile set in place: merge the other inputs into it, or sparsify it."""
    from sfmap_tools.tiles.update import update_tileset

    if output is not None and output.resolve() != inputs[0].resolve():
        raise fail("a tile set is updated in place (only touched tiles are rewritten); leave "
                   "out -o, or copy the tile set first", EXIT_USAGE)
    if options.pop("datum", None) is not None:
        raise fail("--datum does not apply to a tile set: its tiles share the set's datum",
                   EXIT_USAGE)
    if options.pop("require_descriptors", None):
        raise fail("--require-descriptors does not apply to a tile set", EXIT_USAGE)
    with progress_bar(f"{operation}: tiles", None, enabled=not json_output) as advance:
        result = update_tileset(inputs[0], inputs[1:], workers=workers,
                                scheduler=scheduler, progress=advance, **options)
    report_tileset(result, json_output)


def report_tileset(result: Any, json_output: bool) -> None:
    """Print what a tiling or tile-set update did."""
    report(result, json_output, _tileset_lines)


def _tileset_lines(result: Any) -> Iterator[str]:
    yield (f"{result.manifest}: {result.tiles} tiles, {result.frames_owned} frames "
           f"(+{result.frames_halo} halo copies); {len(result.tiles_written)} tiles written, "
           f"{result.bytes_written / 1e6:.2f} MB, {result.seconds:.1f} s ({result.workers})")
    for session, counts in result.to_dict()["sessions"].items():
        yield (f"  {session}: in {counts['frames_in']}, kept {counts['kept']}, replaced "
               f"{counts['replaced']}, discarded {counts['discarded']}")


def sparsify_command(
    source: Annotated[Path, typer.Argument(help="Map to sparsify, or an ENU tile set "
                                                "(*.sfmap-tiles.json, updated in place).")],
    output: Annotated[Path | None, typer.Option("-o", "--output",
                                                help="Sparse map to write.")] = None,
    xi: XI = 0.4, policy: POLICY = "incremental", radius: RADIUS = 20.0, heading_gate: GATE = 90.0,
    denominator: DENOMINATOR = "all", occlusion: OCCLUSION = None,
    without_depth: WITHOUT_DEPTH = "keep",
    max_side: MAX_SIDE = None, quality: QUALITY = None, grey: GREY = False,
    codec: CODEC = None, for_devices: FOR_DEVICES = False, redact: REDACT = None,
    redact_method: REDACT_METHOD = "blur", workers: WORKERS = 1,
    scheduler: SCHEDULER = None,
    overwrite: OVERWRITE = False, json_output: JSON = False,
) -> None:
    """Keep a sparse subset of a map's frames by co-visibility (SF-Loc): a frame joins unless
    it is co-visible at or above XI with a kept frame. Prints frames in, added, replaced and
    discarded per session, storage and MB per km before and after.

    A tile set is sparsified tile by tile (each frame decided by the tile owning it, with its
    halo in view) and rewritten in place, in parallel with --workers or --scheduler.

    Example: sfmap sparsify drive.sfmap.h5 --xi 0.4 -o drive-sparse.sfmap.h5
    """
    _run([source], output, "sparsify", overwrite, json_output, workers, scheduler, xi=xi,
         policy=policy,
         radius_m=radius, heading_gate_deg=heading_gate, denominator=denominator,
         occlusion_tolerance=occlusion, without_depth=without_depth,
         images=image_options(max_side, quality, grey, for_devices, codec, redact,
                              redact_method))


def merge_command(
    inputs: Annotated[list[Path], typer.Argument(help="Maps to merge, in order (the first is "
                                                      "the base map, or an ENU tile set to "
                                                      "merge the others into in place).")],
    output: Annotated[Path | None, typer.Option("-o", "--output",
                                                help="Merged map to write.")] = None,
    xi: XI = 0.4, policy: POLICY = "incremental", radius: RADIUS = 20.0, heading_gate: GATE = 90.0,
    denominator: DENOMINATOR = "all", occlusion: OCCLUSION = None,
    without_depth: WITHOUT_DEPTH = "keep",
    datum: Annotated[str | None, typer.Option(help="LAT,LON,H of the output ENU origin "
                                                   "(default: the first input's).")] = None,
    require_descriptors: Annotated[list[str] | None, typer.Option(
        help="Refuse unless every input has this descriptor set from the same model.")] = None,
    max_side: MAX_SIDE = None, quality: QUALITY = None, grey: GREY = False,
    codec: CODEC = None, for_devices: FOR_DEVICES = False, redact: REDACT = None,
    redact_method: REDACT_METHOD = "blur", workers: WORKERS = 1,
    scheduler: SCHEDULER = None,
    overwrite: OVERWRITE = False, json_output: JSON = False,
) -> None:
    """Merge multi-session maps: frames of later inputs are added where they show new views,
    replace co-visible frames when the policy scores them higher (freshness: newer sessions
    win), else are discarded. Poses are re-expressed in the output datum exactly.

    Into a tile set, each new frame goes to the tile owning it (and to the halos that hold
    it); only the tiles whose frames change are rewritten, the manifest last.

    Example: sfmap merge base.sfmap.h5 drive2.sfmap.h5 --policy freshness -o city.sfmap.h5

    Example: sfmap merge city.sfmap-tiles.json drive2.sfmap.h5 --workers 2
    """
    from sfmap_format import Datum

    out_datum = None
    if datum is not None:
        lat, lon, h = parse_triple(datum, "--datum", "LAT,LON,H in degrees and metres")
        out_datum = Datum(origin_lat_deg=lat, origin_lon_deg=lon, origin_height_m=h)
    _run(inputs, output, "merge", overwrite, json_output, workers, scheduler, xi=xi,
         policy=policy,
         radius_m=radius, heading_gate_deg=heading_gate, denominator=denominator,
         occlusion_tolerance=occlusion, without_depth=without_depth, datum=out_datum,
         require_descriptors=require_descriptors or [],
         images=image_options(max_side, quality, grey, for_devices, codec, redact,
                              redact_method))


def register(app: typer.Typer) -> None:
    app.command("sparsify")(sparsify_command)
    app.command("merge")(merge_command)
