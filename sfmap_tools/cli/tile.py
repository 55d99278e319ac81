"""``sfmap tile``: split geo-referenced maps into an ENU tile set with halos."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_USAGE, fail, parse_triple, progress_bar
from .merge import report_tileset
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

TILESET_SUFFIX = ".sfmap-tiles.json"


def tile_command(
    inputs: Annotated[list[Path], typer.Argument(help="Geo-referenced maps to tile (frame ids "
                                                      "unique across them).")],
    output: Annotated[Path, typer.Option("-o", "--output",
                                         help=f"Tile-set manifest to write (*{TILESET_SUFFIX});"
                                              " tile files go to a folder beside it.")],
    size: Annotated[float, typer.Option(help="Tile side, metres.", min=1.0)] = 500.0,
    halo: Annotated[float, typer.Option(help="Halo, metres: frames this near a tile's square "
                                             "are copied into it (>= the merge radius).",
                                        min=0.0)] = 30.0,
    datum: Annotated[str | None, typer.Option(help="LAT,LON,H of the set's ENU origin "
                                                   "(default: the first input's).")] = None,
    zip_tiles: Annotated[bool, typer.Option("--zip", help="Write .sfmap.zip tiles (default "
                                                          "HDF5).")] = False,
    max_side: MAX_SIDE = None, quality: QUALITY = None, grey: GREY = False,
    codec: CODEC = None, for_devices: FOR_DEVICES = False, redact: REDACT = None,
    redact_method: REDACT_METHOD = "blur", workers: WORKERS = 1,
    scheduler: SCHEDULER = None,
    overwrite: OVERWRITE = False, json_output: JSON = False,
) -> None:
    """Split maps into square tiles of one ENU datum: each tile file owns the frames inside
    its square and carries a halo of its neighbours' frames within --halo metres, so merge and
    sparsify can work on tiles independently (spec section 16). Tiles are written in parallel
    with --workers or on a Dask cluster with --scheduler; the manifest is written last.

    Example: sfmap tile city.sfmap.h5 -o city.sfmap-tiles.json --size 500 --halo 30
    """
    from sfmap_format import Datum
    from sfmap_tools.tiles.write import tile_maps

    if not output.name.lower().endswith(TILESET_SUFFIX):
        raise fail(f"{output}: name the manifest *{TILESET_SUFFIX}", EXIT_USAGE)
    if halo >= size:
        raise fail(f"--halo ({halo} m) must be smaller than --size ({size} m)", EXIT_USAGE)
    if output.exists() and not overwrite:
        raise fail(f"{output}: exists; pass --overwrite to replace it", EXIT_USAGE)
    grid_datum = None
    if datum is not None:
        lat, lon, h = parse_triple(datum, "--datum", "LAT,LON,H in degrees and metres")
        grid_datum = Datum(origin_lat_deg=lat, origin_lon_deg=lon, origin_height_m=h)
    with progress_bar("tile: writing tiles", None, enabled=not json_output) as advance:
        result = tile_maps(inputs, output, size_m=size, halo_m=halo, datum=grid_datum,
                           encoding="zip" if zip_tiles else "hdf5",
                           images=image_options(max_side, quality, grey, for_devices, codec,
                                                redact, redact_method),
                           overwrite=overwrite, workers=workers, scheduler=scheduler,
                           progress=advance)
    report_tileset(result, json_output)


def register(app: typer.Typer) -> None:
    app.command("tile")(tile_command)
