"""Format benchmark: write throughput and peak memory, open time, random frame reads.

    python benchmarks/format_bench.py [--frames 20000] [--workdir DIR]

Generates a map of N frames with realistic blob sizes (about 22 KB JPEG at 512x384, about 4 KB
depth PNG at 64x48, one 512-D float16 descriptor) in both encodings. Each measurement runs in
a fresh subprocess so peak RSS is that step's own. Targets (issue 2): write peak RSS < 300 MB,
open + read all frame metadata < 1 s, random frame read < 5 ms. Prints a table and writes
JSON next to the maps.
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

TARGETS = {"write_peak_rss_mb": 300.0, "open_s": 1.0, "random_read_ms": 5.0}


def _blobs(seed: int = 0, variants: int = 16) -> tuple[list[bytes], list[bytes]]:
    """A few JPEGs and depth PNGs of realistic size, reused across frames (content is irrelevant
    to I/O speed, size is not)."""
    import cv2

    from sfmap_format.codecs import depth_to_counts, encode_depth_png, encode_jpeg

    rng = np.random.default_rng(seed)
    images, depths = [], []
    for _ in range(variants):
        noise = rng.normal(128, 60, (384, 512, 3)).astype(np.float32)
        smooth = cv2.GaussianBlur(noise, (0, 0), 1.4)
        images.append(encode_jpeg(np.clip(smooth, 0, 255).astype(np.uint8), quality=60))
        ramp = np.linspace(3, 60, 48)[:, None] + rng.normal(0, 1.5, (48, 64))
        depths.append(encode_depth_png(depth_to_counts(ramp)))
    return images, depths


def step_write(path: Path, frames: int) -> dict:
    from sfmap_format import Camera, Datum, DescriptorSetInfo, Frame, MapWriter, ModelCard, Session

    images, depths = _blobs()
    rng = np.random.default_rng(1)
    camera = Camera.pinhole("cam", 512, 384, 400, 400, 255.5, 191.5)
    depth_camera = camera.scaled("cam-depth", 64, 48)
    card = ModelCard(name="bench", version="1", dim=512)
    start = time.perf_counter()
    with MapWriter(path, datum=Datum(origin_lat_deg=48.1, origin_lon_deg=11.5,
                                     origin_height_m=500.0),
                   cameras=[camera, depth_camera], sessions=[Session(session_id="s0")],
                   overwrite=True) as writer:
        writer.add_descriptor_set(DescriptorSetInfo(name="vlad", card=card))
        for i in range(frames):
            row = rng.normal(size=512)
            writer.add_frame(
                Frame(frame_id=f"f{i:07d}", session_id="s0", camera_id="cam",
                      timestamp_ns=i * 200_000_000, t_world_cam=np.array([9.5 * i, 0.0, 1.5]),
                      q_world_cam=np.array([1.0, 0.0, 0.0, 0.0]), image_quality=60,
                      scores={"freshness": 0.0}, depth_camera_id="cam-depth", depth_unit_m=0.01),
                image=images[i % len(images)], depth=depths[i % len(depths)],
                descriptors={"vlad": row / np.linalg.norm(row)})
    seconds = time.perf_counter() - start
    return {"frames_per_s": frames / seconds, "write_s": seconds,
            "file_mb": path.stat().st_size / 1e6,
            "mean_jpeg_kb": float(np.mean([len(b) for b in images]) / 1e3),
            "mean_depth_kb": float(np.mean([len(b) for b in depths]) / 1e3)}


def step_read(path: Path, frames: int) -> dict:
    from sfmap_format import open_map

    start = time.perf_counter()
    sfmap = open_map(path)
    _ = sfmap.frames.t_world_cam.sum(), len(sfmap.frames.frame_id)
    open_s = time.perf_counter() - start
    rng = np.random.default_rng(2)
    byte_reads, decoded_reads = [], []
    for index in rng.integers(0, len(sfmap), 200):
        t0 = time.perf_counter()
        sfmap.image_bytes(int(index)), sfmap.depth_bytes(int(index))
        t1 = time.perf_counter()
        sfmap.image(int(index)), sfmap.depth(int(index))
        t2 = time.perf_counter()
        byte_reads.append(t1 - t0)
        decoded_reads.append(t2 - t1)
    t0 = time.perf_counter()
    _ = np.asarray(sfmap.descriptors("vlad")[:]).astype(np.float32).sum()
    descriptor_s = time.perf_counter() - t0
    sfmap.close()
    return {"open_s": open_s, "random_read_ms": float(np.median(byte_reads) * 1e3),
            "random_read_decode_ms": float(np.median(decoded_reads) * 1e3),
            "all_descriptors_s": descriptor_s}


def _run_step(step: str, path: Path, frames: int) -> dict:
    result = subprocess.run([sys.executable, __file__, "--step", step, "--path", str(path),
                             "--frames", str(frames)], capture_output=True, text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--step", choices=("write", "read"), help=argparse.SUPPRESS)
    parser.add_argument("--path", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.step:
        result = (step_write if args.step == "write" else step_read)(args.path, args.frames)
        result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(result))
        return
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="sfmap-format-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    results = {}
    for encoding, suffix in (("hdf5", "h5"), ("zip", "zip")):
        path = workdir / f"bench.sfmap.{suffix}"
        write = _run_step("write", path, args.frames)
        read = _run_step("read", path, args.frames)
        results[encoding] = {"write": write, "read": read}
        path.unlink()
    sizes = results["hdf5"]["write"]
    print(f"format benchmark: {args.frames} frames, JPEG {sizes['mean_jpeg_kb']:.1f}"
          f" KB, depth {sizes['mean_depth_kb']:.1f} KB, 512-D float16")
    header = f"{'encoding':8} {'write f/s':>10} {'write RSS MB':>13} {'file MB':>8} " \
             f"{'open s':>7} {'read ms':>8} {'read+decode ms':>15} {'read RSS MB':>12}"
    print(header)
    for encoding, r in results.items():
        w, rd = r["write"], r["read"]
        print(f"{encoding:8} {w['frames_per_s']:10.0f} {w['peak_rss_mb']:13.0f} "
              f"{w['file_mb']:8.0f} {rd['open_s']:7.3f} {rd['random_read_ms']:8.3f} "
              f"{rd['random_read_decode_ms']:15.2f} {rd['peak_rss_mb']:12.0f}")
    for encoding, r in results.items():
        checks = {"write_peak_rss_mb": r["write"]["peak_rss_mb"], "open_s": r["read"]["open_s"],
                  "random_read_ms": r["read"]["random_read_ms"]}
        verdict = ", ".join(f"{k} {v:.3g} {'<' if v < TARGETS[k] else '>='} {TARGETS[k]:g}"
                            f" {'ok' if v < TARGETS[k] else 'MISSED'}" for k, v in checks.items())
        print(f"targets {encoding}: {verdict}")
    (workdir / "format_bench.json").write_text(json.dumps(results, indent=2))
    print(f"json: {workdir / 'format_bench.json'}")


if __name__ == "__main__":
    main()
