"""What a large tile-set manifest costs: parse, validate, info, query and the localizer's tile
window, at 10^4 .. 2 x 10^5 tiles (the 64 MiB manifest limit holds about 2 x 10^5).

    python benchmarks/tileset_manifest_bench.py [--tiles 10000 50000 200000]
                                                [--workdir out/tileset-bench]

Each tile names its own (empty) file, so the figures are the manifest's and the per-tile file
checks' cost, not the cost of opening real maps (which ``tiles_bench.py`` measures). The
quadratic duplicate-key check of earlier versions is timed beside the linear one as the
baseline, on the same keys.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sfmap_format.tiles import TileFiles, TileSet, validate_tileset  # noqa: E402
from sfmap_tools.query.frames import FrameQuery, query_tileset  # noqa: E402
from sfmap_tools.tiles.write import tileset_summary  # noqa: E402

DATUM = {"kind": "geodetic", "crs": "EPSG:4979", "origin_lat_deg": 48.0,
         "origin_lon_deg": 11.0, "origin_height_m": 500.0}


def write_set(folder: Path, count: int) -> Path:
    """A manifest of ``count`` 500 m ENU tiles on a square, each with its own empty file."""
    tiles_dir = folder / "t"
    tiles_dir.mkdir(parents=True, exist_ok=True)
    side = int(count ** 0.5) + 1
    tiles = []
    for k in range(count):
        i, j = k % side, k // side
        name = f"t/{i}_{j}.sfmap.zip"
        (folder / name).touch()
        tiles.append({"key": f"{i}/{j}", "path": name, "sha256": "0" * 64,
                      "map_id": "00000000-0000-4000-8000-000000000001", "frame_count": 10,
                      "owned_count": 8, "extent": {"min_lat": 48.0, "min_lon": 11.0,
                                                   "max_lat": 48.001, "max_lon": 11.001}})
    manifest = folder / "big.sfmap-tiles.json"
    manifest.write_text(json.dumps({
        "format": "sfmap-tileset", "format_version": "1.1", "tileset_id": "bench",
        "grid": {"scheme": "enu", "size_m": 500.0, "halo_m": 30.0, "datum": DATUM},
        "tiles": tiles}))
    return manifest


def timed(action) -> float:  # noqa: ANN001 - any callable
    started = time.perf_counter()
    try:
        action()
    except Exception:  # noqa: BLE001 - the empty tile files make tile reads fail; timed anyway
        pass
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tiles", type=int, nargs="+", default=[10_000, 50_000, 200_000])
    parser.add_argument("--workdir", type=Path, default=Path("out/tileset-bench"))
    options = parser.parse_args()
    print("| tiles | manifest MB | parse s | validate s | info s | query s | tile paths s "
          "| duplicate keys: linear / quadratic s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for count in options.tiles:
        manifest = write_set(options.workdir / f"n{count}", count)
        tileset = TileSet.read(manifest)
        keys = [t.key for t in tileset.tiles]
        linear = timed(lambda: [k for k, n in Counter(keys).items() if n > 1])
        sample = keys[:min(len(keys), 20_000)]  # the old check, on at most 20,000 keys
        quadratic = timed(lambda: {k for k in sample if sample.count(k) > 1})
        files = TileFiles(manifest)
        near = FrameQuery(near=(48.0, 11.0), radius_m=50.0)
        print(f"| {count} | {manifest.stat().st_size / 1e6:.1f} "
              f"| {timed(lambda: TileSet.read(manifest)):.2f} "
              f"| {timed(lambda: validate_tileset(manifest)):.2f} "
              f"| {timed(lambda: tileset_summary(manifest)):.2f} "
              f"| {timed(lambda: query_tileset(manifest, near)):.2f} "
              f"| {timed(lambda: [files.path(t) for t in tileset.tiles]):.2f} "
              f"| {linear:.3f} / {quadratic:.1f} (on {len(sample)} keys) |")


if __name__ == "__main__":
    main()
