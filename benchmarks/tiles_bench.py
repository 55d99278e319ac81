"""Tile sets at city scale: parallel tiling and sparsification, incremental merges, localizing
across tile borders, and remote tiles over HTTP.

    python benchmarks/tiles_bench.py [--frames 1000000] [--workdir DIR] [--size 500]
                                     [--halo 30] [--loc-workdir DIR] [--skip-city]
                                     [--ways serial processes cluster] [--city-only]

1. **City**: scale_bench's generated map (frames 4 m apart on streets 4 km long and 30 m
   apart: 1,000,000 frames are 4,000 km of street), tiled (``tile_maps``) and sparsified
   (``update_tileset``) in three ways, each in a fresh process: in process, on Dask's process
   scheduler with 2 workers, and on a ``distributed.LocalCluster`` of 2 workers. Prints wall
   times, the speed-up against one process, the peak RSS of the coordinating process and of
   each worker, the largest tile, and whether the three kept the same frames.
2. **Incremental**: one new 10 km session (2,500 frames on the first streets, 1 m to the side)
   merged into the sparsified city: time, tiles and bytes written, against the full rebuild
   (tiling and sparsifying again) measured in step 1.
3. **Localization**: loc_bench's synthetic 300 m street (``--loc-workdir`` reuses its maps)
   in 25 m tiles: SAS(10) + FGO(10) over the map file and over the tile set, availability
   within 0.5 m, median latency, tile borders crossed and the most tiles open at once.
4. **HTTP**: the same tile set served by a local range-serving ``http.server``: bytes
   downloaded per km driven, cold cache and warm cache.

Writes ``tiles_bench.json`` to the work folder.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def _owned_ids(manifest: Path) -> dict[str, list[str]]:
    from sfmap_format import open_map
    from sfmap_format.tiles import TileSet

    out = {}
    for tile in TileSet.read(manifest).tiles:
        with open_map(manifest.parent / tile.path, lazy=True) as sfmap:
            out[tile.key] = sfmap.column("frame_id", np.arange(tile.owned_count or 0)
                                         ).astype(str).tolist()
    return out


def run_config(city: Path, folder: Path, how: str, size: float, halo: float) -> dict:
    """One tiling + sparsify of the city (runs in its own process)."""
    from sfmap_tools.tiles.update import update_tileset
    from sfmap_tools.tiles.write import tile_maps

    cluster = None
    options: dict = {}
    if how == "processes":
        options = {"workers": 2}
    elif how == "cluster":
        from distributed import LocalCluster

        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                               dashboard_address=None)
        options = {"scheduler": cluster.scheduler_address}
    manifest = folder / "city.sfmap-tiles.json"
    start = time.perf_counter()
    tiled = tile_maps([city], manifest, size_m=size, halo_m=halo, **options)
    tile_s = time.perf_counter() - start
    start = time.perf_counter()
    sparse = update_tileset(manifest, xi=0.4, **options)
    sparse_s = time.perf_counter() - start
    if cluster is not None:
        cluster.close()
    ids = _owned_ids(manifest)
    digest = hashlib.sha256(json.dumps(ids, sort_keys=True).encode()).hexdigest()
    from sfmap_tools.tiles.write import tileset_summary

    summary = tileset_summary(manifest)
    workers = {**tiled.worker_peak_rss_kb}
    for node, kb in sparse.worker_peak_rss_kb.items():
        workers[node] = max(workers.get(node, 0), kb)
    return {"how": how, "tile_s": tile_s, "sparsify_s": sparse_s, "tiles": tiled.tiles,
            "frames_in": tiled.frames_in, "frames_kept": sparse.frames_owned,
            "halo_copies": sparse.frames_halo, "bytes": summary["bytes"],
            "largest_tile_frames": summary["largest_tile_frames"],
            "worker_peak_rss_mb": sorted(kb / 1024 for kb in workers.values()),
            "coordinator_peak_rss_mb":
                resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "frames_digest": digest}


def new_session(path: Path, km: float = 10.0) -> Path:
    """A drive of ``km`` along the city's first streets, 1 m beside the mapped lane."""
    import cv2

    from sfmap_format import Camera, Datum, DescriptorSetInfo, Frame, MapWriter, ModelCard, Session
    from sfmap_format.codecs import depth_to_counts, encode_depth_png

    rng = np.random.default_rng(7)
    camera = Camera.pinhole("cam", 64, 48, 40.0, 40.0, 31.5, 23.5)
    grid = camera.scaled("cam-depth", 8, 6)
    jpeg = cv2.imencode(".jpg", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))[1].tobytes()
    depth = encode_depth_png(depth_to_counts(np.full((6, 8), 12.0)))
    frames = int(km * 1000 / 4)
    with MapWriter(path, datum=Datum(origin_lat_deg=30.5, origin_lon_deg=114.3,
                                     origin_height_m=20.0), cameras=[camera, grid],
                   sessions=[Session(session_id="new")], overwrite=True) as writer:
        writer.add_descriptor_set(DescriptorSetInfo(name="d", card=ModelCard(
            name="bench", version="1", dim=128)))
        for i in range(frames):
            row = rng.normal(size=128)
            writer.add_frame(
                Frame(frame_id=f"n{i:07d}", session_id="new", camera_id="cam",
                      timestamp_ns=10**17 + i * 10**8,
                      t_world_cam=np.array([4.0 * (i % 1000), 30.0 * (i // 1000) + 1.0, 1.5]),
                      q_world_cam=np.array([0.5, 0.5, -0.5, 0.5]),
                      depth_camera_id="cam-depth", depth_unit_m=0.01),
                image=jpeg, depth=depth, descriptors={"d": row / np.linalg.norm(row)})
    return path


def city_section(work: Path, frames: int, size: float, halo: float,
                 ways: tuple[str, ...] = ("serial", "processes", "cluster")) -> dict:
    from scale_bench import make_map

    city = work / f"city-{frames}.sfmap.h5"
    if not city.exists():
        start = time.perf_counter()
        make_map(city, frames)
        print(f"generated {frames} frames in {time.perf_counter() - start:.0f} s")
    runs = {}
    for how in ways:
        folder = work / f"tiles-{how}"
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir()
        out = subprocess.run([sys.executable, __file__, "--run-config", how, "--city", str(city),
                              "--workdir", str(folder), "--size", str(size), "--halo",
                              str(halo)], capture_output=True, text=True, check=True)
        runs[how] = json.loads(out.stdout.strip().splitlines()[-1])
        row = runs[how]
        print(f"{how:10} tile {row['tile_s']:7.1f} s  sparsify {row['sparsify_s']:7.1f} s  "
              f"tiles {row['tiles']}  kept {row['frames_kept']} of {row['frames_in']}  "
              f"largest tile {row['largest_tile_frames']} frames  coordinator "
              f"{row['coordinator_peak_rss_mb']:.0f} MB  workers "
              f"{', '.join(f'{m:.0f}' for m in row['worker_peak_rss_mb'])} MB")
    if "serial" not in runs:
        return {"runs": runs, "city": str(city)}
    base = runs["serial"]["tile_s"] + runs["serial"]["sparsify_s"]
    for how in (w for w in ways if w != "serial"):
        total = runs[how]["tile_s"] + runs[how]["sparsify_s"]
        tile = runs["serial"]["tile_s"] / runs[how]["tile_s"]
        sparsify = runs["serial"]["sparsify_s"] / runs[how]["sparsify_s"]
        print(f"speed-up {how}: {base / total:.2f}x (tile {tile:.2f}x, "
              f"sparsify {sparsify:.2f}x)")
    same = len({r["frames_digest"] for r in runs.values()}) == 1
    print(f"same frames kept by all three: {same}")
    return {"runs": runs, "same_frames": same, "city": str(city)}


def incremental_section(work: Path, city_report: dict) -> dict:
    from sfmap_tools.tiles.update import update_tileset
    from sfmap_tools.tiles.write import tileset_summary

    manifest = work / "tiles-processes" / "city.sfmap-tiles.json"
    session = new_session(work / "new-10km.sfmap.h5")
    before = tileset_summary(manifest)
    start = time.perf_counter()
    result = update_tileset(manifest, [session], xi=0.4, policy="freshness", workers=2)
    seconds = time.perf_counter() - start
    rebuild = city_report["runs"]["processes"]
    row = {"seconds": seconds, "tiles_written": len(result.tiles_written),
           "tiles": result.tiles, "bytes_written": result.bytes_written,
           "set_bytes": before["bytes"], "rebuild_s": rebuild["tile_s"] + rebuild["sparsify_s"],
           "kept_new": result.to_dict()["sessions"].get("new", {}).get("kept")}
    print(f"merge of a 10 km session: {seconds:.1f} s, {row['tiles_written']} of {row['tiles']} "
          f"tiles, {row['bytes_written'] / 1e6:.1f} MB written (the set: "
          f"{row['set_bytes'] / 1e6:.0f} MB); full rebuild {row['rebuild_s']:.0f} s "
          f"({row['rebuild_s'] / seconds:.0f}x)")
    return row


def localization_section(work: Path, loc_work: Path) -> dict:
    from loc_bench import synthetic_case

    from sfmap_tools.localize import Localizer, LocalizerConfig
    from sfmap_tools.localize.tiles import TiledLocalizer
    from sfmap_tools.tiles.write import tile_maps
    from tests.http_helpers import serve

    map_path, queries = synthetic_case(loc_work, 300.0)
    config = LocalizerConfig(retrieval="sas", fgo_window=10)

    def drive(localizer) -> dict:
        errors, ms, windows, most_open = [], [], [], 0
        for image, stamp, odometry, truth in queries:
            result = localizer.localize(image, stamp, odometry)
            ms.append(result.timings_ms["total"])
            if isinstance(localizer, TiledLocalizer):
                windows.append(localizer.window_tiles)
                most_open = max(most_open, len(localizer.open_tiles))
            errors.append(np.inf if result.T_world_cam is None
                          else float(np.linalg.norm(result.T_world_cam[:2, 3] - truth[:2])))
        e = np.array(errors)
        return {"availability_0.5m": float(np.mean(e < 0.5)), "median_ms": float(np.median(ms)),
                "borders_crossed": sum(a != b for a, b in zip(windows, windows[1:])),
                "most_tiles_open": most_open}

    with Localizer.from_map(map_path, config) as localizer:
        whole = drive(localizer)
    truth = np.array([q[3] for q in queries])
    km = float(np.linalg.norm(np.diff(truth[:, :2], axis=0), axis=1).sum() / 1000)
    print(f"localization, {len(queries)} queries over {km * 1000:.0f} m: map file "
          f"{whole['availability_0.5m']:.3f} within 0.5 m, {whole['median_ms']:.0f} ms median")
    report = {"map": whole, "km": km, "map_bytes": map_path.stat().st_size}
    for size, halo, window in ((25.0, 10.0, 15.0), (100.0, 30.0, None)):
        name = f"tiles {size:.0f} m, halo {halo:.0f} m"
        published = work / f"www-{size:.0f}"
        shutil.rmtree(published, ignore_errors=True)
        manifest = published / "street.sfmap-tiles.json"
        tile_maps([map_path], manifest, size_m=size, halo_m=halo)
        set_bytes = sum(p.stat().st_size for p in (published / "street.tiles").iterdir())
        with TiledLocalizer.open(manifest, config, window_m=window) as localizer:
            tiled = drive(localizer)
            window_m = localizer.window_m
        cache = work / f"cache-{size:.0f}"
        shutil.rmtree(cache, ignore_errors=True)
        with serve(published) as (_, base):
            url = base + manifest.name
            with TiledLocalizer.open(url, config, cache_dir=cache, window_m=window) as localizer:
                remote = drive(localizer)
                cold = localizer.bytes_downloaded
            with TiledLocalizer.open(url, config, cache_dir=cache, window_m=window) as localizer:
                drive(localizer)
                warm = localizer.bytes_downloaded
        print(f"{name}, window {window_m:.0f} m: {tiled['availability_0.5m']:.3f} within 0.5 m, "
              f"{tiled['median_ms']:.0f} ms median, {tiled['borders_crossed']} window changes, "
              f"at most {tiled['most_tiles_open']} tiles open; over HTTP "
              f"{remote['availability_0.5m']:.3f}, cold cache {cold / 1e6:.2f} MB "
              f"({cold / 1e6 / km:.1f} MB per km driven; the set {set_bytes / 1e6:.2f} MB, the "
              f"map file {report['map_bytes'] / 1e6:.2f} MB), warm cache {warm} bytes")
        report[name] = {"tiles": tiled, "http": remote, "window_m": window_m,
                        "cold_bytes": cold, "warm_bytes": warm, "set_bytes": set_bytes}
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--size", type=float, default=500.0)
    parser.add_argument("--halo", type=float, default=30.0)
    parser.add_argument("--loc-workdir", type=Path, default=None,
                        help="loc_bench's work folder, to reuse its synthetic maps")
    parser.add_argument("--skip-city", action="store_true")
    parser.add_argument("--ways", nargs="+", default=["serial", "processes", "cluster"],
                        choices=["serial", "processes", "cluster"],
                        help="which runs of the city section (the speed-up needs serial)")
    parser.add_argument("--city-only", action="store_true",
                        help="stop after the city section")
    parser.add_argument("--run-config", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--city", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    if args.run_config:
        print(json.dumps(run_config(args.city, args.workdir, args.run_config, args.size,
                                    args.halo)))
        return
    work = args.workdir or Path(tempfile.mkdtemp(prefix="tiles-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    report: dict = {}
    if not args.skip_city:
        report["city"] = city_section(work, args.frames, args.size, args.halo, tuple(args.ways))
        if "processes" in args.ways and not args.city_only:
            report["incremental"] = incremental_section(work, report["city"])
    if not args.city_only:
        report["localization"] = localization_section(work, args.loc_workdir or work / "loc")
    (work / "tiles_bench.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {work / 'tiles_bench.json'}")


if __name__ == "__main__":
    main()
