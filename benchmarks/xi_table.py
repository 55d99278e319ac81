"""Frames, MB per km and frame spacing of sparsified maps for Xi 0.6 / 0.5 / 0.4 / 0.3.

    python benchmarks/xi_table.py [--length 1000] [--workdir DIR]

Maps: a synthetic street session (``sfmap synth``, 512x384 at 5 Hz, 8 m/s, exact depth,
geo-referenced with its noisy GNSS), KITTI 06 (stereo depth) and KITTI 07 (monocular, depth
from posed neighbours) from ../shared/data when present. Each is built once and sparsified at
every Xi with the default co-visibility (all cells, 20 m radius, 90 degree heading gate).
The paper's figures for comparison (its 16.3 km of one-way road, 512x384 JPEG): Xi 0.4 gives
2.97 MB/km and 9.5 m between frames, Xi 0.3 gives 2.02 MB/km and 13.9 m.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "kitti"
XIS = (0.6, 0.5, 0.4, 0.3)
PAPER = {0.4: (2.97, 9.5), 0.3: (2.02, 13.9)}


def build_sources(work: Path, length: float) -> dict[str, Path]:
    from sfmap_format import Datum
    from sfmap_tools.build import build
    from sfmap_tools.georef import GeorefOptions
    from sfmap_tools.synth import SynthConfig, generate

    maps = {}
    scene = work / "scene"
    if not scene.exists():
        generate(scene, SynthConfig(length_m=length, sessions=1, seed=11))
    synthetic = work / "synthetic.sfmap.h5"
    if not synthetic.exists():
        build(scene / "session-a", synthetic, georef=GeorefOptions(pose_graph=True))
    maps["synthetic"] = synthetic
    k06 = DATA / "seq06_frames000-050_stereo"
    if k06.is_dir():
        out = work / "kitti06.sfmap.h5"
        if not out.exists():
            build(k06, out, datum=Datum.local())
        maps["KITTI 06 (stereo depth)"] = out
    k07 = DATA / "seq07_frames000-159"
    if k07.is_dir():
        out = work / "kitti07.sfmap.h5"
        if not out.exists():
            build(k07, out, datum=Datum.local(), depth="posed", importer_options={
                "poses": DATA / "groundtruth_poses_with_timestamps" / "07.txt"})
        maps["KITTI 07 (posed depth)"] = out
    return maps


#: Posed-frame depth is sparse (a few per cent of cells): with the paper's all-cells denominator
#: no pair reaches any Xi, so that map is sparsified with the valid-cells denominator.
DENOMINATOR = {"KITTI 07 (posed depth)": "valid"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--length", type=float, default=1000.0)
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    from sfmap_format import open_map
    from sfmap_tools.curate.merge import sparsify_map
    from sfmap_tools.curate.stats import coverage

    work = args.workdir or Path(tempfile.mkdtemp(prefix="xi-table-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, path in build_sources(work, args.length).items():
        with open_map(path) as m:
            full = coverage(m)
            rows.append({"map": name, "xi": None, "frames": len(m),
                         "mb_per_km": path.stat().st_size / 1e6 / (full.road_length_m / 1e3),
                         "spacing_m": full.mean_spacing_m, "road_km": full.road_length_m / 1e3})
        for xi in XIS:
            out = work / f"{path.stem}-xi{xi}.sfmap.h5"
            result = sparsify_map(path, out, xi=xi, overwrite=True,
                                  denominator=DENOMINATOR.get(name, "all")).to_dict()
            with open_map(out) as m:
                cov = coverage(m)
            rows.append({"map": name, "xi": xi, "frames": result["frames_out"],
                         "mb_per_km": result["mb_per_km_after"], "spacing_m": cov.mean_spacing_m,
                         "road_km": result["road_km_after"]})
    print(f"{'map':26} {'Xi':>4} {'frames':>7} {'road km':>8} {'MB/km':>7} {'spacing m':>10} "
          f"{'paper MB/km, m':>15}")
    for row in rows:
        xi = "all" if row["xi"] is None else f"{row['xi']:.1f}"
        paper = PAPER.get(row["xi"])
        print(f"{row['map']:26} {xi:>4} {row['frames']:7d} {row['road_km']:8.3f} "
              f"{row['mb_per_km']:7.2f} {row['spacing_m']:10.2f} "
              f"{'' if paper is None else f'{paper[0]:.2f}, {paper[1]:.1f}':>15}")
    print("\nocclusion-aware co-visibility (z-buffer, 10 % tolerance) at Xi 0.4:")
    for name, path in build_sources(work, args.length).items():
        plain = work / f"{path.stem}-xi0.4.sfmap.h5"
        occluded = work / f"{path.stem}-xi0.4-occlusion.sfmap.h5"
        sparsify_map(path, occluded, xi=0.4, occlusion_tolerance=0.1, overwrite=True,
                     denominator=DENOMINATOR.get(name, "all"))
        with open_map(plain) as a, open_map(occluded) as b:
            kept_a, kept_b = set(a.frames.frame_id), set(b.frames.frame_id)
        jaccard = len(kept_a & kept_b) / len(kept_a | kept_b)
        rows.append({"map": name, "xi": 0.4, "occlusion_tolerance": 0.1,
                     "frames": len(kept_b), "frames_without_occlusion": len(kept_a),
                     "jaccard_with_plain": jaccard})
        print(f"  {name:26} {len(kept_a)} -> {len(kept_b)} frames, {jaccard:.2f} of the frames "
              "in either selection are in both")
    (work / "xi_table.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"JSON: {work / 'xi_table.json'}")


if __name__ == "__main__":
    main()
