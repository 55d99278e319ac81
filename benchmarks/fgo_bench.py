"""The localizer's factor graph on its own: time per solve and pose error on generated windows
(KITTI-like camera, forward motion, 10 % outlier matches, noisy odometry and map depths), the
current solver against the one of an earlier commit loaded from git in the same run.

    python benchmarks/fgo_bench.py [--baseline 52ba263] [--frames 10] [--landmarks 80]
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from sfmap_format import Camera
from sfmap_tools.localize import fgo

REPO = Path(__file__).resolve().parents[1]
CAMERA = Camera.pinhole("q", 1241, 376, 718.0, 718.0, 620.0, 187.0)


def baseline_module(commit: str) -> ModuleType:
    """``sfmap_tools/localize/fgo.py`` as it was at ``commit``."""
    source = subprocess.run(["git", "show", f"{commit}:sfmap_tools/localize/fgo.py"], cwd=REPO,
                            check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "fgo_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("fgo_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["fgo_baseline"] = module
    spec.loader.exec_module(module)
    return module


def window(rng: np.random.Generator, frames: int, landmarks: int
           ) -> tuple[list[fgo.WindowFrame], list[np.ndarray]]:
    """Frames 1.2 m apart looking forward, their PnP-sized start errors and matches."""
    truth, out = [], []
    for k in range(frames):
        T = np.eye(4)
        T[:3, 3] = [0.1 * k, 0.0, 1.2 * k]
        truth.append(T)
    for T in truth:
        world = T[:3, 3] + rng.uniform([-10, -2, 5], [10, 2, 40], (landmarks, 3))
        cam = (world - T[:3, 3]) @ T[:3, :3]
        pixels = cam[:, :2] / cam[:, 2:] * 718.0 + [620.0, 187.0]
        pixels += rng.normal(0, 0.7, pixels.shape)
        outlier = rng.random(landmarks) < 0.1
        pixels[outlier] += rng.normal(0, 30, (int(outlier.sum()), 2))
        map_pose = np.eye(4)
        map_pose[:3, 3] = T[:3, 3] + [0, 0, -3]
        local = (world - map_pose[:3, 3]) * np.exp(rng.normal(0, 0.02, (landmarks, 1)))
        start, odometry = T.copy(), T.copy()
        start[:3, 3] += rng.normal(0, 0.05, 3)
        odometry[:3, 3] += rng.normal(0, 0.01, 3)
        out.append(fgo.WindowFrame(start, odometry, CAMERA, pixels.astype(np.float32), local,
                                   np.repeat(map_pose[None], landmarks, axis=0),
                                   np.full(landmarks, 0.03)))
    return out, truth


def measure(module: ModuleType, windows: list, repeats: int) -> tuple[float, float, float]:
    """Median ms per solve, mean and worst position error (m) over the windows."""
    times, errors = [], []
    for frames, truth in windows:
        copies = [module.WindowFrame(**vars(f)) for f in frames]
        start = time.perf_counter()
        for _ in range(repeats):
            solution = module.optimise_window(copies)
        times.append((time.perf_counter() - start) / repeats * 1000)
        errors += [float(np.linalg.norm(p[:3, 3] - T[:3, 3]))
                   for p, T in zip(solution.poses, truth)]
    return float(np.median(times)), float(np.mean(errors)), float(np.max(errors))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="52ba263",
                        help="commit whose solver is the baseline (default: the last "
                             "least_squares one)")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--landmarks", type=int, default=80,
                        help="matches per frame (LocalizerConfig.fgo_landmarks)")
    parser.add_argument("--windows", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    windows = [window(rng, args.frames, args.landmarks) for _ in range(args.windows)]
    rows = {"current": measure(fgo, windows, args.repeats),
            f"baseline {args.baseline}": measure(baseline_module(args.baseline), windows,
                                                 args.repeats)}
    print(f"{args.windows} windows of {args.frames} frames x {args.landmarks} matches")
    print(f"{'solver':24s} {'ms/solve':>9s} {'mean err cm':>12s} {'max err cm':>11s}")
    for name, (ms, mean, worst) in rows.items():
        print(f"{name:24s} {ms:9.1f} {100 * mean:12.2f} {100 * worst:11.2f}")
    current, base = rows["current"][0], rows[f"baseline {args.baseline}"][0]
    print(f"speed-up: {base / current:.2f}x")


if __name__ == "__main__":
    main()
