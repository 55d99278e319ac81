"""Dense posed-frame depth (``sfmap build --depth posed``, ``sfmap densify``) against
reference depth.

    python benchmarks/posed_depth_bench.py [--length 200] [--workdir DIR] [--confirming N]
        [--fill-views N] [--grow-rounds N]

1. Synthetic street (``sfmap synth``, 512x384, exact rendered depth): one session built with
   its exact depth and with ``--depth posed``, once with the drifting odometry as poses and
   once with the ground-truth poses.
2. The same session as a COLMAP model (ground-truth poses, 150 sparse points per image lifted
   from the exact depth, like an SfM run's): imported (sparse depth), then ``densify``.
3. KITTI 06 stereo sample in ../shared/data (when present): left images only with
   ``--depth posed``, and imported without depth then ``densify``-ed, against the SGBM stereo
   depth of the same frames (agreement, not truth).

For every pair of maps it compares the depth grids cell by cell where both are valid and prints
the valid fraction of the dense grids, the median and 90th percentile of
``|dense - reference| / reference``, the share over 10 %, and seconds per frame; then the peak
RSS of the process. Writes JSON to the work folder.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
KITTI06 = REPO.parent / "shared" / "data" / "kitti" / "seq06_frames000-050_stereo"


def compare(posed_path: Path, reference_path: Path) -> dict:
    from sfmap_format import open_map

    errors, fractions = [], []
    with open_map(posed_path) as posed, open_map(reference_path) as reference:
        for i in range(len(posed)):  # both in time order
            mine, theirs = posed.depth(i), reference.depth(i)
            fractions.append(0.0 if mine is None else float(mine.valid.mean()))
            if mine is None or theirs is None:
                continue
            both = mine.valid & theirs.valid
            errors.append(np.abs(mine.metres[both] - theirs.metres[both]) / theirs.metres[both])
    error = np.concatenate(errors) if errors else np.zeros(0)
    return {"frames": len(fractions), "valid_fraction": float(np.mean(fractions)),
            "cells_compared": int(error.size),
            "rel_error_median": float(np.median(error)) if error.size else None,
            "rel_error_p90": float(np.percentile(error, 90)) if error.size else None,
            "share_over_10pct": float(np.mean(error > 0.1)) if error.size else None}


def timed_build(source: Path, output: Path, **options) -> float:
    from sfmap_format import Datum
    from sfmap_tools.build import build

    start = time.perf_counter()
    build(source, output, datum=Datum.local(), overwrite=True, **options)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--length", type=float, default=200.0, help="synthetic route, metres")
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--confirming", type=int, default=None,
                        help="neighbours that must confirm a pixel (sfmap densify --confirming; "
                             "default theirs: 1 for a photo set, else 2)")
    parser.add_argument("--fill-views", type=int, default=16,
                        help="neighbours that may fill empty cells in the densified rows "
                             "(sfmap densify --fill-views; 0: the sweep alone)")
    parser.add_argument("--grow-rounds", type=int, default=None,
                        help="rounds the second pass grows the frames' cells (sfmap densify "
                             "--grow-rounds, default theirs; 0: the neighbours' cells only)")
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    from sfmap_tools.depth.densify import DensifySettings, densify_map
    from sfmap_tools.depth.fill import FillSettings

    settings = DensifySettings(fill=FillSettings(views=args.fill_views))
    if args.grow_rounds is not None:
        settings = replace(settings, fill=replace(settings.fill, grow_rounds=args.grow_rounds))
    if args.confirming is not None:
        settings = replace(settings, min_confirming=args.confirming, photo_set_confirming=None)
    from sfmap_tools.synth import SynthConfig, generate
    from sfmap_tools.synth.colmap import write_colmap_model

    work = args.workdir or Path(tempfile.mkdtemp(prefix="posed-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = {}
    scene = work / "scene"
    if not scene.exists():
        generate(scene, SynthConfig(length_m=args.length, sessions=1, seed=3))
    session = scene / "session-a"
    exact = work / "exact.sfmap.h5"
    timed_build(session, exact)
    truth_poses = work / "session-gt"
    if not truth_poses.exists():
        shutil.copytree(session, truth_poses)
        shutil.copy(session / "groundtruth.txt", truth_poses / "poses.txt")
    for label, source in (("synthetic, odometry poses", session),
                          ("synthetic, true poses", truth_poses)):
        out = work / f"posed-{source.name}.sfmap.h5"
        seconds = timed_build(source, out, depth="posed", posed_depth=settings)
        rows[label] = {**compare(out, exact), "build_s": seconds}
    colmap = work / "colmap"
    if not colmap.exists():
        write_colmap_model(truth_poses, colmap, points=150)
    imported, dense = work / "colmap-import.sfmap.h5", work / "colmap-dense.sfmap.h5"
    timed_build(colmap, imported)
    rows["COLMAP import, sparse"] = {**compare(imported, exact), "build_s": 0.0}
    start = time.perf_counter()
    densify_map(imported, dense, settings=settings, overwrite=True)
    rows["COLMAP import, densified"] = {**compare(dense, exact),
                                        "build_s": time.perf_counter() - start}
    if KITTI06.is_dir():
        stereo, posed = work / "kitti-stereo.sfmap.h5", work / "kitti-posed.sfmap.h5"
        timed_build(KITTI06, stereo)
        seconds = timed_build(KITTI06, posed, depth="posed", posed_depth=settings)
        rows["KITTI 06 mono vs stereo"] = {**compare(posed, stereo), "build_s": seconds}
        bare, densified = work / "kitti-bare.sfmap.h5", work / "kitti-densified.sfmap.h5"
        timed_build(KITTI06, bare, depth="none")
        start = time.perf_counter()
        densify_map(bare, densified, settings=settings, overwrite=True)
        rows["KITTI 06 densified vs stereo"] = {**compare(densified, stereo),
                                                "build_s": time.perf_counter() - start}
    else:
        print(f"skipped KITTI: {KITTI06} not present")
    print(f"{'case':28} {'frames':>6} {'valid':>7} {'cells':>7} {'median':>7} {'p90':>7} "
          f"{'>10%':>6} {'s/frame':>8}")
    for label, row in rows.items():
        row["s_per_frame"] = row["build_s"] / row["frames"]
        print(f"{label:28} {row['frames']:6d} {row['valid_fraction']:7.3f} "
              f"{row['cells_compared']:7d} {row['rel_error_median']:7.3f} "
              f"{row['rel_error_p90']:7.3f} {row['share_over_10pct']:6.3f} "
              f"{row['s_per_frame']:8.2f}")
    rows["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {rows['peak_rss_mb']:.0f} MB")
    (work / "posed_depth_bench.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"JSON: {work / 'posed_depth_bench.json'}")


if __name__ == "__main__":
    main()
