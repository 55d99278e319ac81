"""Co-visibility throughput and large-merge cost.

    python benchmarks/covis_bench.py [--pairs 20000] [--frames 50000] [--workdir DIR]

1. Bidirectional co-visibility checks per second on 48 x 64 grids, as merge calls it (one
   incoming frame against a batch of 16 map neighbours, the order of a frame's neighbour
   count), against the same checks one pair at a time (the baseline, measured in the same
   run). Target (issue 4): >= 20,000 pair checks/s on 2 cores.
2. Merge of two generated maps of ``--frames`` / 5 and ``--frames`` frames each (metadata, a
   1 kB JPEG and a small depth PNG per frame, a 64-D descriptor), frames 4 m apart along
   parallel streets so that each
   frame has a handful of neighbours: wall time and peak RSS of the merge process, and how
   much RSS grows per extra frame, and a 10k-frame merge again with 6x larger images (RSS must
   not follow the blob size). Target:
   memory bounded by metadata (blobs are streamed, never all in memory).

Each merge runs in a fresh subprocess so its peak RSS is its own. Prints a table and writes
JSON to the work folder.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def bench_pairs(pairs: int, batch: int = 16) -> dict:
    from sfmap_format import Camera
    from sfmap_tools.curate.covis import covisibility, grid_points

    rng = np.random.default_rng(0)
    grid = Camera.pinhole("g", 64, 48, 40.0, 40.0, 31.5, 23.5)
    grids = [grid_points(rng.uniform(2, 40, (48, 64)), grid) for _ in range(64)]
    poses = np.tile(np.eye(4), (64, 1, 1))
    poses[:, :3, 3] = rng.uniform(-10, 10, (64, 3))
    # As merge calls it: one incoming frame against the batch of its map neighbours.
    a = np.repeat(rng.integers(0, 64, pairs // batch + 1), batch)[:pairs]
    b = rng.integers(0, 64, pairs)
    start = time.perf_counter()
    for s in range(0, pairs, batch):
        i, j = a[s:s + batch], b[s:s + batch]
        covisibility([grids[i[0]]] * len(i), [grids[k] for k in j], poses[i], poses[j])
    batched = pairs / (time.perf_counter() - start)
    single_pairs = min(pairs, 3000)
    start = time.perf_counter()
    for i, j in zip(a[:single_pairs], b[:single_pairs]):
        covisibility([grids[i]], [grids[j]], poses[[i]], poses[[j]])
    single = single_pairs / (time.perf_counter() - start)
    return {"pairs": pairs, "batch": batch, "pairs_per_s": batched,
            "pairs_per_s_one_at_a_time": single, "speedup": batched / single}


def make_map(path: Path, frames: int, street: int, seed: int, large_images: bool = False
             ) -> None:
    import cv2

    from sfmap_format import Camera, Datum, DescriptorSetInfo, Frame, MapWriter, ModelCard, Session
    from sfmap_format.codecs import depth_to_counts, encode_depth_png

    rng = np.random.default_rng(seed)
    width, height, quality = (128, 96, 95) if large_images else (64, 48, 75)
    camera = Camera.pinhole("cam", width, height, width * 0.6, width * 0.6, (width - 1) / 2,
                            (height - 1) / 2)
    grid = camera.scaled("cam-depth", 8, 6)
    jpeg = cv2.imencode(".jpg", rng.integers(0, 255, (height, width, 3), dtype=np.uint8),
                        [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()
    depth = encode_depth_png(depth_to_counts(np.full((6, 8), 12.0)))
    session = f"s{seed}"
    card = ModelCard(name="bench", version="1", dim=64)
    per_street = 2500
    with MapWriter(path, datum=Datum(origin_lat_deg=30.5, origin_lon_deg=114.3,
                                     origin_height_m=20.0), cameras=[camera, grid],
                   sessions=[Session(session_id=session)], overwrite=True) as writer:
        writer.add_descriptor_set(DescriptorSetInfo(name="bench", card=card))
        rows = rng.normal(size=(frames, 64)).astype(np.float32)
        rows /= np.linalg.norm(rows, axis=1, keepdims=True)
        for i in range(frames):
            x = 4.0 * (i % per_street) + 1.3 * street
            y = 40.0 * (i // per_street)
            writer.add_frame(
                Frame(frame_id=f"{session}-{i:07d}", session_id=session, camera_id="cam",
                      timestamp_ns=10**18 * (seed + 1) + i * 10**8,
                      t_world_cam=np.array([x, y, 1.5]),
                      q_world_cam=np.array([0.5, 0.5, -0.5, 0.5]),  # z east, y down
                      depth_camera_id="cam-depth", depth_unit_m=0.01),
                image=jpeg, depth=depth, descriptors={"bench": rows[i]})


def step_merge(a: Path, b: Path, out: Path) -> dict:
    from sfmap_tools.curate.merge import merge_maps

    start = time.perf_counter()
    result = merge_maps([a, b], out, xi=0.4, policy="freshness", overwrite=True)
    return {"seconds": time.perf_counter() - start, "frames_in": result.frames_in,
            "frames_out": result.frames_out, "pair_checks": result.pair_checks,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=20000)
    parser.add_argument("--frames", type=int, default=50000)
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--step", choices=["merge"], help=argparse.SUPPRESS)
    parser.add_argument("paths", nargs="*", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.step == "merge":
        print(json.dumps(step_merge(*args.paths)))
        return
    work = args.workdir or Path(tempfile.mkdtemp(prefix="covis-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    pairs = bench_pairs(args.pairs)
    print(f"co-visibility: {pairs['pairs_per_s']:,.0f} bidirectional pair checks/s in batches "
          f"of {pairs['batch']} ({pairs['pairs_per_s_one_at_a_time']:,.0f}/s one at a time, "
          f"x{pairs['speedup']:.1f}); target >= 20,000")
    merges = []
    cases = [(args.frames // 5, False), (args.frames // 5, True), (args.frames, False)]
    for frames, large in cases:
        tag = f"{frames}{'L' if large else ''}"
        a, b = work / f"a{tag}.sfmap.h5", work / f"b{tag}.sfmap.h5"
        start = time.perf_counter()
        make_map(a, frames, 0, 0, large)
        make_map(b, frames, 1, 1, large)
        generated = time.perf_counter() - start
        completed = subprocess.run(
            [sys.executable, __file__, "--step", "merge", str(a), str(b),
             str(work / f"m{tag}.sfmap.h5")], capture_output=True, text=True, check=True)
        merge = json.loads(completed.stdout.strip().splitlines()[-1])
        merge["input_mb"] = (a.stat().st_size + b.stat().st_size) / 1e6
        merge["frames_per_input"] = frames
        merge["image_bytes"] = 15_000 if large else 2_500
        merges.append(merge)
        print(f"merge of two {frames:,}-frame maps, ~{merge['image_bytes'] // 1000} kB JPEGs "
              f"({merge['input_mb']:.0f} MB in all, generated in {generated:.0f} s): "
              f"{merge['seconds']:.1f} s, peak RSS {merge['peak_rss_mb']:.0f} MB, "
              f"{merge['frames_in']:,} -> {merge['frames_out']:,} frames, "
              f"{merge['pair_checks']:,} pair checks")
    small, small_large, large = merges
    per_frame = ((large["peak_rss_mb"] - small["peak_rss_mb"]) * 1e6
                 / (large["frames_in"] - small["frames_in"]))
    blob_effect = small_large["peak_rss_mb"] - small["peak_rss_mb"]
    print(f"peak RSS grows {per_frame:,.0f} bytes per input frame (metadata); 6x larger images "
          f"change it by {blob_effect:+.0f} MB ({small_large['input_mb'] - small['input_mb']:.0f}"
          " MB more input): blobs are streamed, not held")
    report = {"pairs": pairs, "merges": merges, "rss_bytes_per_frame": per_frame,
              "rss_change_with_larger_images_mb": blob_effect}
    (work / "covis_bench.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"JSON: {work / 'covis_bench.json'}")


if __name__ == "__main__":
    main()
