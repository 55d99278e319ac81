"""How map operations grow with map size.

    python benchmarks/scale_bench.py [--sizes 1000 10000 100000 1000000] [--workdir DIR]

For each size, a generated map (frames 4 m apart on a grid of streets, one small shared JPEG
and depth blob, a 128-D float16 descriptor per frame) is written once, then a fresh process
measures: opening it and reading the frame table, building the KD-tree over camera centres
and one 50 m radius query, one top-10 descriptor query (chunked product over the whole
matrix), one SAS step (10 history frames, 20 candidates, 3 yaws), one
``sfmap_tools.query.query`` 50 m radius query, and its peak RSS; then, each in a fresh process,
``sfmap query --near-enu ... --radius 50`` (wall time from process start) and ``sfmap subset``
of a tenth of the map (frames per second). Prints a table with the growth factor of each
column between consecutive sizes.

Then the stored spatial index (format 1.3) against the full scan on the same file (the scan
is what a map without an index gets; the benchmark hides the index to measure it): lazy open,
the first 50 m radius query in a fresh process (and the bytes it read), warm radius and bbox
queries (median of 50 places, each asked once before it is timed), and ``sfmap query``
from process start, each with and without.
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


def make_map(path: Path, frames: int) -> None:
    import cv2

    from sfmap_format import Camera, Datum, DescriptorSetInfo, Frame, MapWriter, ModelCard, Session
    from sfmap_format.codecs import depth_to_counts, encode_depth_png

    rng = np.random.default_rng(0)
    camera = Camera.pinhole("cam", 64, 48, 40.0, 40.0, 31.5, 23.5)
    grid = camera.scaled("cam-depth", 8, 6)
    jpeg = cv2.imencode(".jpg", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))[1].tobytes()
    depth = encode_depth_png(depth_to_counts(np.full((6, 8), 12.0)))
    per_street = 1000
    with MapWriter(path, datum=Datum(origin_lat_deg=30.5, origin_lon_deg=114.3,
                                     origin_height_m=20.0), cameras=[camera, grid],
                   sessions=[Session(session_id="s")], overwrite=True) as writer:
        writer.add_descriptor_set(DescriptorSetInfo(name="d", card=ModelCard(
            name="bench", version="1", dim=128)))
        for start in range(0, frames, 10000):
            rows = rng.normal(size=(min(10000, frames - start), 128)).astype(np.float32)
            rows /= np.linalg.norm(rows, axis=1, keepdims=True)
            for k, row in enumerate(rows):
                i = start + k
                writer.add_frame(
                    Frame(frame_id=f"f{i:08d}", session_id="s", camera_id="cam",
                          timestamp_ns=i * 10**8,
                          t_world_cam=np.array([4.0 * (i % per_street), 30.0 * (i // per_street),
                                                1.5]),
                          q_world_cam=np.array([0.5, 0.5, -0.5, 0.5]),
                          depth_camera_id="cam-depth", depth_unit_m=0.01),
                    image=jpeg, depth=depth, descriptors={"d": row})


def measure(path: Path) -> dict:
    from sfmap_format import open_map
    from sfmap_tools.localize.retrieval import MapIndex, sas, top_k

    out = {}
    start = time.perf_counter()
    sfmap = open_map(path)
    table = sfmap.frames
    poses = table.T_world_cam
    out["open_s"] = time.perf_counter() - start
    start = time.perf_counter()
    index = MapIndex(sfmap.descriptors("d"), poses)
    out["kdtree_s"] = time.perf_counter() - start
    start = time.perf_counter()
    index.tree.query_ball_point(index.centres[len(index) // 2], 50.0)
    out["radius_query_ms"] = (time.perf_counter() - start) * 1e3
    query = np.asarray(sfmap.descriptors("d")[len(index) // 3], np.float32)
    start = time.perf_counter()
    top_k(index, query, 10)
    out["top10_ms"] = (time.perf_counter() - start) * 1e3
    odometry = np.tile(np.eye(4), (10, 1, 1))
    odometry[:, 2, 3] = np.arange(10) * 4.0
    history = [query] * 10
    start = time.perf_counter()
    sas(index, history, odometry)
    out["sas_step_ms"] = (time.perf_counter() - start) * 1e3
    from sfmap_tools.query.frames import FrameQuery
    from sfmap_tools.query.frames import query as frame_query

    centre = tuple(index.centres[len(index) // 2][:2])
    start = time.perf_counter()
    frame_query(sfmap, FrameQuery(near_enu=centre, radius_m=50.0))
    out["api_query_ms"] = (time.perf_counter() - start) * 1e3
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    sfmap.close()
    return out


def _middle(frames: int) -> tuple[float, float]:
    """The centre of the middle frame of make_map's layout."""
    return 4.0 * ((frames // 2) % 1000), 30.0 * ((frames // 2) // 1000)


def _hide_index() -> None:
    """Make every map look like one without a stored index (the full-scan path)."""
    from sfmap_format import SfMap

    SfMap.spatial_index = property(lambda self: None)  # type: ignore[assignment]


def _read_bytes() -> int:
    with open("/proc/self/io") as handle:
        return int(next(line for line in handle if line.startswith("rchar")).split()[1])


def measure_index(path: Path, with_index: bool) -> dict:
    """Query costs through the stored index (lazy open) or by a full scan (eager open)."""
    from sfmap_format import open_map
    from sfmap_tools.query.frames import FrameQuery, query

    if not with_index:
        _hide_index()
    out = {}
    before, start = _read_bytes(), time.perf_counter()
    sfmap = open_map(path, lazy=with_index)
    out["open_s"] = time.perf_counter() - start
    count = len(sfmap)
    x, y = _middle(count)
    start = time.perf_counter()
    first = query(sfmap, FrameQuery(near_enu=(x, y), radius_m=50.0))
    out["first_query_ms"] = (time.perf_counter() - start) * 1e3
    out["read_mb"] = (_read_bytes() - before) / 1e6
    out["hits"] = len(first)
    rng = np.random.default_rng(0)
    points = [(4.0 * rng.integers(0, 1000), 30.0 * rng.integers(0, max(1, count // 1000)))
              for _ in range(50)]
    for name, make in (("radius", lambda p: FrameQuery(near_enu=p, radius_m=50.0)),
                       ("bbox", lambda p: FrameQuery(bbox_enu=(p[0] - 50, p[1] - 50,
                                                               p[0] + 50, p[1] + 50)))):
        times = []
        for point in points:
            query(sfmap, make(point))  # warm: this place's index pages and rows are read
            start = time.perf_counter()
            query(sfmap, make(point))
            times.append(time.perf_counter() - start)
        out[f"warm_{name}_ms"] = float(np.median(times)) * 1e3
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    sfmap.close()
    return out


def cold_query_cli(path: Path, with_index: bool) -> dict:
    """Seconds from process start to the last row of ``sfmap query`` with a 50 m radius and
    with a 100 m box around the middle frame."""
    x, y = _middle(int(path.name.removeprefix("map").split(".")[0]))
    command = [sys.executable, __file__, "--cli-without-index"] if not with_index else \
        [sys.executable, "-m", "sfmap_tools.cli.app"]
    out = {}
    for name, place in (("cli_query_s", ["--near-enu", f"{x},{y}", "--radius", "50"]),
                        ("cli_bbox_s", ["--bbox-enu", f"{x - 50},{y - 50},{x + 50},{y + 50}"])):
        start = time.perf_counter()
        subprocess.run([*command, "query", str(path), *place, "--json"], capture_output=True,
                       check=True)
        out[name] = time.perf_counter() - start
    return out


def cold_cli(path: Path, work: Path) -> dict:
    """Wall time of ``sfmap query`` (process start to last row) and ``sfmap subset`` of
    about a tenth of the map, each a fresh process."""
    # make_map's layout, so that this process stays small: a child's peak RSS on Linux
    # starts from its parent's
    count = int(path.name.removeprefix("map").split(".")[0])
    x, y = _middle(count)
    span = (0.0, 0.1 * 4.0 * (min(count, 1000) - 1))  # a tenth of every street
    command = [sys.executable, "-m", "sfmap_tools.cli.app"]
    start = time.perf_counter()
    subprocess.run([*command, "query", str(path), "--near-enu", f"{x},{y}", "--radius", "50",
                    "--json"], capture_output=True, check=True)
    cli_query = time.perf_counter() - start
    out = work / "subset.sfmap.h5"
    start = time.perf_counter()
    done = subprocess.run([sys.executable, __file__, "--cli-rss", "subset", str(path),
                           "--bbox-enu",
                           f"{span[0]},-1e9,{span[1]},1e9", "-o", str(out), "--overwrite",
                           "--json"], capture_output=True, text=True, check=True)
    seconds = time.perf_counter() - start
    frames = json.loads(done.stdout)["frames_out"]
    rss = float(done.stderr.rsplit("peak_rss_mb=", 1)[1].split()[0])
    return {"cli_query_s": cli_query, "subset_frames_per_s": frames / seconds,
            "subset_peak_rss_mb": rss}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000, 1000000])
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--step", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--index-step", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--without-index", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--cli-without-index", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--only-index", action="store_true",
                        help="measure only the index table (skip KD-tree, SAS and subset)")
    if sys.argv[1:2] in (["--cli-without-index"], ["--cli-rss"]):  # the sfmap CLI, in here
        if sys.argv[1] == "--cli-without-index":  # on a map with its index hidden
            _hide_index()
        else:  # reporting its peak memory
            import atexit
            atexit.register(lambda: print(
                f"peak_rss_mb={resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}",
                file=sys.stderr))
        from sfmap_tools.cli.app import main as cli_main
        sys.argv = ["sfmap", *sys.argv[2:]]
        cli_main()
        return
    args = parser.parse_args()
    if args.step is not None:
        print(json.dumps(measure(args.step)))
        return
    if args.index_step is not None:
        print(json.dumps(measure_index(args.index_step, not args.without_index)))
        return
    work = args.workdir or Path(tempfile.mkdtemp(prefix="scale-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    index_rows: list[dict] = []
    for size in args.sizes:
        path = work / f"map{size}.sfmap.h5"
        if not path.exists():
            start = time.perf_counter()
            make_map(path, size)
            print(f"wrote {size:,} frames in {time.perf_counter() - start:.0f} s "
                  f"({path.stat().st_size / 1e6:.0f} MB)")
        if not args.only_index:
            done = subprocess.run([sys.executable, __file__, "--step", str(path)],
                                  capture_output=True, text=True, check=True)
            rows.append({"frames": size, **json.loads(done.stdout.strip().splitlines()[-1]),
                         **cold_cli(path, work)})
        for with_index in (True, False):
            step = [sys.executable, __file__, "--index-step", str(path)]
            done = subprocess.run(step + ([] if with_index else ["--without-index"]),
                                  capture_output=True, text=True, check=True)
            index_rows.append({"frames": size, "index": with_index,
                               **json.loads(done.stdout.strip().splitlines()[-1]),
                               **cold_query_cli(path, with_index)})
    if rows:
        _print_table(rows, ["open_s", "kdtree_s", "radius_query_ms", "top10_ms", "sas_step_ms",
                            "api_query_ms", "cli_query_s", "subset_frames_per_s",
                            "subset_peak_rss_mb", "peak_rss_mb"])
    print("stored spatial index (index=1) against the full scan (index=0):")
    _print_table(index_rows, ["index", "open_s", "first_query_ms", "read_mb", "warm_radius_ms",
                              "warm_bbox_ms", "cli_query_s", "cli_bbox_s", "hits",
                              "peak_rss_mb"],
                 growth=False)
    for size in args.sizes:
        pair = {r["index"]: r for r in index_rows if r["frames"] == size}
        cold = pair[False]["cli_query_s"] / pair[True]["cli_query_s"]
        warm = pair[False]["warm_radius_ms"] / pair[True]["warm_radius_ms"]
        print(f"{size:9,d} frames: sfmap query {cold:.1f}x faster from cold, "
              f"warm radius query {warm:.0f}x")
    (work / "scale_bench.json").write_text(json.dumps({"scale": rows, "index": index_rows},
                                                      indent=2) + "\n")
    print(f"JSON: {work / 'scale_bench.json'}")


def _print_table(rows: list[dict], keys: list[str], growth: bool = True) -> None:
    print(f"{'frames':>9} " + " ".join(f"{k:>15}" for k in keys))
    previous = None
    for row in rows:
        print(f"{row['frames']:9,d} " + " ".join(f"{float(row[k]):15.3f}" for k in keys))
        if growth and previous is not None:
            print(f"{'growth':>9} " + " ".join(f"{row[k] / max(previous[k], 1e-9):14.1f}x"
                                                 for k in keys))
        previous = row


if __name__ == "__main__":
    main()
