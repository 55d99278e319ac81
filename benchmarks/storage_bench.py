"""Storage per km: sparse structure-frame maps against a conventional feature map.

    python benchmarks/storage_bench.py [--workdir DIR_OF_XI_TABLE]

Uses the maps ``benchmarks/xi_table.py`` wrote (run it first with the same ``--workdir``): the
synthetic 1 km session in full and sparsified at Xi 0.5 / 0.4 / 0.3. The conventional map
keeps every frame with its local features, as HLoc and ORB-SLAM3 maps do: here the SIFT
features the localizer extracts (up to 2048 per frame, counted on a sample of frames), stored
as keypoint (x, y, scale, angle: 4 x float32) plus descriptor, either float32 (HLoc's feature
files) or uint8 (COLMAP's database). Images and depth are not counted for it. Prints MB per km
and the ratio, next to the paper's table (ORB-SLAM3 403.5 MB/km, HLoc 1972 MB/km, SF-Loc
2.97 MB/km at Xi 0.4).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

PAPER = {"ORB-SLAM3": 403.5, "HLoc": 1972.0, "SF-Loc (Xi 0.4)": 2.97}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workdir", type=Path, required=True,
                        help="the work folder of benchmarks/xi_table.py")
    parser.add_argument("--sample", type=int, default=40, help="frames to count features on")
    args = parser.parse_args()
    from sfmap_format import open_map
    from sfmap_tools.curate.stats import coverage
    from sfmap_tools.describe.features import SiftFeatures

    full = args.workdir / "synthetic.sfmap.h5"
    if not full.exists():
        raise SystemExit(f"{full} not found: run benchmarks/xi_table.py --workdir "
                         f"{args.workdir} first")
    with open_map(full) as m:
        km = coverage(m).road_length_m / 1000
        picks = np.linspace(0, len(m) - 1, min(args.sample, len(m))).astype(int)
        sift = SiftFeatures()
        counts = [len(sift.extract(m.image(int(i))).keypoints) for i in picks]
        frames = len(m)
    per_frame = float(np.mean(counts))
    rows = []
    for label, descriptor_bytes in (("feature map, float32 SIFT (HLoc-like)", 128 * 4),
                                    ("feature map, uint8 SIFT (COLMAP-like)", 128)):
        size = frames * per_frame * (16 + descriptor_bytes)
        rows.append((label, frames, size / 1e6 / km))
    for xi in (None, 0.5, 0.4, 0.3):
        path = full if xi is None else args.workdir / f"{full.stem}-xi{xi}.sfmap.h5"
        with open_map(path) as m:
            rows.append((f"sfmap, {'all frames' if xi is None else f'Xi {xi}'}", len(m),
                         path.stat().st_size / 1e6 / km))
    reference = next(r[2] for r in rows if r[0] == "sfmap, Xi 0.4")
    print(f"synthetic 1 km street, {per_frame:.0f} SIFT features per frame on average "
          f"({len(counts)} frames counted)")
    print(f"{'map':40} {'frames':>7} {'MB/km':>9} {'x sfmap Xi 0.4':>15}")
    for label, count, mb in rows:
        print(f"{label:40} {count:7d} {mb:9.2f} {mb / reference:15.1f}")
    print("paper: " + ", ".join(f"{k} {v} MB/km" for k, v in PAPER.items()))
    (args.workdir / "storage_bench.json").write_text(json.dumps(
        {"features_per_frame": per_frame, "road_km": km,
         "rows": [{"map": r[0], "frames": r[1], "mb_per_km": r[2]} for r in rows]},
        indent=2) + "\n")


if __name__ == "__main__":
    main()
