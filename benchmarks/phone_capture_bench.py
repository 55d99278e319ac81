"""Phone captures: a capture whose photos are stored turned (EXIF orientation 6, camera, poses
and depth of the stored pixels, as COLMAP or OpenSfM report a portrait phone photo) against
its upright original, through build, densify and localize.

    python benchmarks/phone_capture_bench.py [--workdir DIR] [--length 120] [--rate 4]

Prints, for both copies: frames written and turned, valid depth cells after build and after
``densify`` (the plane sweep from the posed frames), and session B localized against each
(single-frame retrieval, no factor graph): queries ok and the position difference between
the two maps' fixes; then the same queries turned a quarter (a phone held the other way) on
the phone map. The ratios say whether the phone copy gives the same map and the same fixes.
Writes ``phone_capture_bench.json`` to the work folder.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sfmap_format import Datum, open_map  # noqa: E402
from sfmap_tools.build import build  # noqa: E402
from sfmap_tools.depth.densify import densify_map  # noqa: E402
from sfmap_tools.describe.descriptor_sets import describe_map  # noqa: E402
from sfmap_tools.localize import Localizer, LocalizerConfig  # noqa: E402
from sfmap_tools.synth import SynthConfig, generate  # noqa: E402
from tests.phone_helpers import phone_copy  # noqa: E402

DATUM = Datum(origin_lat_deg=30.5, origin_lon_deg=114.3, origin_height_m=20.0)


def _valid_fraction(path: Path) -> float:
    with open_map(path) as sfmap:
        cells = [np.isfinite(sfmap.depth(i).metres).mean() for i in range(len(sfmap))
                 if sfmap.frames.has_depth[i]]
    return float(np.mean(cells)) if cells else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--length", type=float, default=120.0)
    parser.add_argument("--rate", type=float, default=4.0)
    args = parser.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="phone-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(work / "scene", ignore_errors=True)
    generate(work / "scene", SynthConfig(length_m=args.length, sessions=2, width=384,
                                         height=288, rate_hz=args.rate, seed=4,
                                         overlap_shift=0.3, gnss_outlier_rate=0.0))
    upright = work / "scene" / "session-a"
    shutil.copy(upright / "groundtruth.txt", upright / "poses.txt")
    shutil.rmtree(work / "phone-a", ignore_errors=True)
    sources = {"upright": upright, "phone": phone_copy(upright, work / "phone-a")}
    figures: dict[str, dict[str, object]] = {}
    for name, source in sources.items():
        started = time.perf_counter()
        summary = build(source, work / f"{name}.sfmap.h5", datum=DATUM, overwrite=True)
        built_s = time.perf_counter() - started
        started = time.perf_counter()
        densify_map(work / f"{name}.sfmap.h5", work / f"{name}-dense.sfmap.h5", overwrite=True)
        dense_s = time.perf_counter() - started
        describe_map(work / f"{name}-dense.sfmap.h5", work / f"{name}-map.sfmap.h5", dim=64,
                     overwrite=True)
        figures[name] = {"frames": summary.frames_written, "warnings": summary.warnings,
                         "valid_depth_built": _valid_fraction(work / f"{name}.sfmap.h5"),
                         "valid_depth_densified": _valid_fraction(
                             work / f"{name}-dense.sfmap.h5"),
                         "build_s": built_s, "densify_s": dense_s}
    folder = work / "scene" / "session-b"
    names = [line.split()[1] for line in (folder / "images.txt").read_text().splitlines()]
    queries = [cv2.cvtColor(cv2.imread(str(folder / n)), cv2.COLOR_BGR2RGB) for n in names]
    config = LocalizerConfig(retrieval="single", fgo_window=1)
    fixes: dict[str, list[np.ndarray | None]] = {}
    for name in ("upright", "phone"):
        with Localizer.from_map(work / f"{name}-map.sfmap.h5", config) as localizer:
            fixes[name] = [localizer.localize(q, k).T_world_cam for k, q in enumerate(queries)]
        with Localizer.from_map(work / f"{name}-map.sfmap.h5", config) as localizer:
            fixes[f"{name}-turned"] = [
                localizer.localize(np.ascontiguousarray(np.rot90(q, k=-1)), k,
                                   orientation=6).T_world_cam for k, q in enumerate(queries)]
    both = [k for k in range(len(queries))
            if fixes["upright"][k] is not None and fixes["phone"][k] is not None]
    gaps = [float(np.linalg.norm(fixes["phone"][k][:3, 3] - fixes["upright"][k][:3, 3]))
            for k in both]
    ok = {name: sum(f is not None for f in found) for name, found in fixes.items()}
    report = {"maps": figures, "queries": len(queries), "ok": ok,
              "fixes_on_both": len(both),
              "median_gap_m": float(np.median(gaps)) if gaps else None,
              "max_gap_m": float(np.max(gaps)) if gaps else None}
    print(f"{'map':8} {'frames':>6} {'valid built':>11} {'densified':>9} {'ok':>4} "
          f"{'ok turned':>9}")
    for name in ("upright", "phone"):
        f = figures[name]
        print(f"{name:8} {f['frames']:6d} {f['valid_depth_built']:11.3f} "
              f"{f['valid_depth_densified']:9.3f} {ok[name]:4d} {ok[name + '-turned']:9d}")
    u, p = figures["upright"], figures["phone"]
    print(f"phone / upright: densified valid cells {p['valid_depth_densified'] / max(u['valid_depth_densified'], 1e-9):.3f}, "  # noqa: E501
          f"queries ok {ok['phone'] / max(ok['upright'], 1):.3f}; fixes on both maps "
          f"{len(both)} of {len(queries)}, position gap median "
          f"{report['median_gap_m'] or float('nan'):.3f} m, max {report['max_gap_m'] or float('nan'):.3f} m")  # noqa: E501
    (work / "phone_capture_bench.json").write_text(json.dumps(report, indent=2, default=str))
    print(f"written {work / 'phone_capture_bench.json'}")


if __name__ == "__main__":
    main()
