"""PnP solvers alone: the localizer's USAC path against OpenCV's classic RANSAC and the
pycolmap peer, on the same generated correspondences.

    python benchmarks/pnp_bench.py [--repeats 50]

Correspondences: points 5-40 m in front of a KITTI-like 720 x 218 pinhole (the localizer's
feature image), 0.7 px noise, outliers uniform over the image; for each count and inlier
ratio it prints each solver's mean time per solve, the inliers it kept and its position
error, and the ratio of each to USAC (the default). loc_bench's "SAS(10) + PnP" against
"SAS(10) + pycolmap" is this comparison inside the whole query; SAS(10) + FGO(10) adds the
factor graph, which the peer does not run.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sfmap_format import Camera  # noqa: E402
from sfmap_tools.localize.geometry import solve_pnp  # noqa: E402

CAMERA = Camera.pinhole("kitti-720", 720, 218, 410.0, 410.0, 359.5, 108.5)
CASES = ((400, 0.6), (300, 0.5), (150, 0.3), (60, 0.4), (40, 0.5))


def correspondences(count: int, inlier_ratio: float, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """World points (the camera at the origin, identity pose) and their noisy pixels."""
    world = np.column_stack([rng.uniform(-10, 10, count), rng.uniform(-3, 2, count),
                             rng.uniform(5, 40, count)])
    pixels = world[:, :2] / world[:, 2:] * 410.0 + [359.5, 108.5]
    outliers = rng.random(count) > inlier_ratio
    pixels[outliers] = rng.uniform([0, 0], [720, 218], (int(outliers.sum()), 2))
    pixels += rng.normal(0, 0.7, pixels.shape)
    return world, pixels.astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()
    solvers = ["usac", "opencv"]
    if importlib.util.find_spec("pycolmap") is not None:
        solvers.append("pycolmap")
    else:
        print("pycolmap not installed: the peer is left out")
    rng = np.random.default_rng(0)
    print(f"{'count':>5} {'inliers':>7} {'solver':9} {'ms':>7} {'x usac':>7} {'kept':>5} "
          f"{'error m':>8}")
    for count, ratio in CASES:
        world, pixels = correspondences(count, ratio, rng)
        timings = {}
        for solver in solvers:
            started = time.perf_counter()
            for _ in range(args.repeats):
                found = solve_pnp(world, pixels, CAMERA, 15, 3.0, solver)
            timings[solver] = (time.perf_counter() - started) / args.repeats * 1e3
            error = (float(np.linalg.norm(found.T_world_cam[:3, 3]))
                     if found.T_world_cam is not None else float("nan"))
            print(f"{count:5d} {ratio:7.1f} {solver:9} {timings[solver]:7.2f} "
                  f"{timings[solver] / timings['usac']:7.2f} {len(found.inliers):5d} "
                  f"{error:8.4f}")


if __name__ == "__main__":
    main()
