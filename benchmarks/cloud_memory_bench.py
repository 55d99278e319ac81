"""Memory of the merged depth cloud the exports write (nerfstudio ``sparse_pc.ply``, kapture
``points3d.txt``): running per-voxel sums against keeping every lifted cell.

    python benchmarks/cloud_memory_bench.py [--frames 1500] [--voxel 0.1] [--workdir DIR]

A generated street map (``--frames`` frames 1 m apart, a 64x48 depth grid each) is lifted
frame by frame into :class:`~sfmap_tools.exporters.cloud.VoxelSums` (what the nerfstudio and
kapture exports use) and, as the baseline in the same run, into
:class:`~sfmap_tools.exporters.cloud.DepthCells` (every cell kept until the merge, what the
COLMAP export needs for its tracks). Prints the peak of Python-allocated memory
(``tracemalloc``), the time and the points of each, and checks that both give the same cloud.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sfmap_format import open_map  # noqa: E402
from sfmap_tools.exporters.cloud import DepthCells, VoxelSums  # noqa: E402
from tests.tiling_helpers import write_street_map  # noqa: E402


def _measure(path: Path, voxel: float, running: bool) -> tuple[np.ndarray, float, float]:
    """The merged points, the peak traced memory (MB) and the seconds of one accumulator."""
    with open_map(path) as sfmap:
        tracemalloc.start()
        started = time.perf_counter()
        if running:
            sums = VoxelSums(voxel)
            for i in range(len(sfmap)):
                sums.add(sfmap, i)
            points, _ = sums.merged()
        else:
            cells = DepthCells()
            for i in range(len(sfmap)):
                cells.add(sfmap, i)
            points = cells.merged(voxel).points
        seconds = time.perf_counter() - started
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return points, peak / 2**20, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=1500)
    parser.add_argument("--voxel", type=float, default=0.1)
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="cloud-memory-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    path = work / f"street-{args.frames}.sfmap.h5"
    if not path.exists():
        centres = np.stack([np.arange(float(args.frames)), np.zeros(args.frames)], 1)
        write_street_map(path, centres, np.ones(args.frames, int))
    baseline, baseline_mb, baseline_s = _measure(path, args.voxel, running=False)
    points, peak_mb, seconds = _measure(path, args.voxel, running=True)
    same = baseline.shape == points.shape and np.allclose(points, baseline, rtol=0, atol=1e-9)
    print(f"{args.frames} frames, voxel {args.voxel}: {len(points)} points "
          f"({'the same cloud' if same else 'CLOUDS DIFFER'})")
    print(f"every cell kept (DepthCells):  peak {baseline_mb:7.1f} MB, {baseline_s:6.1f} s")
    print(f"running sums (VoxelSums):      peak {peak_mb:7.1f} MB, {seconds:6.1f} s")
    print(f"memory ratio {baseline_mb / peak_mb:.2f}x, time ratio {baseline_s / seconds:.2f}x")
    if not same:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
