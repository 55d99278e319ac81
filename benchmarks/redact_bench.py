"""Redaction quality on hand-counted faces and plates: recall and image area changed per
threshold.

    python benchmarks/redact_bench.py [--workdir DIR]

The labelled sample is ``benchmarks/data/redaction_labels.json``: 53 frames of ../shared/data
with cars or people (KITTI 07 and 06, the ORB-SLAM3 TUM capture of the formats corpus), the
faces and plates in them marked by hand (the file says how). For each class and score
threshold it prints the recall (a marked object counts as redacted when at least half of its
box lies inside the regions that class's detector replaces, margins included), the mean share
of each image's pixels replaced, the replaced regions per frame, and the detector's median
time per image; then the same at the thresholds ``sfmap --redact`` uses. Writes JSON to the
work folder. Skips with a message when ../shared/data is absent.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
LABELS = REPO / "benchmarks" / "data" / "redaction_labels.json"
THRESHOLDS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
COVERED = 0.5


def detect_all(images: list[dict]) -> tuple[dict[str, list], dict[str, float]]:
    """Every candidate region of each class in each image (threshold 0) and each detector's
    median milliseconds per image."""
    from sfmap_tools.redact.faces import CenterFace
    from sfmap_tools.redact.plates import PlateTexture

    detectors = {"faces": CenterFace(), "plates": PlateTexture()}
    found: dict[str, list] = {name: [] for name in detectors}
    times: dict[str, list[float]] = {name: [] for name in detectors}
    for item in images:
        pixels = cv2.cvtColor(cv2.imread(str(DATA / item["path"]), cv2.IMREAD_COLOR),
                              cv2.COLOR_BGR2RGB)
        item["size"] = pixels.shape[:2]
        for name, detector in detectors.items():
            started = time.perf_counter()
            found[name].append(detector.detect(pixels, 0.0))
            times[name].append((time.perf_counter() - started) * 1000)
    return found, {name: float(np.median(t)) for name, t in times.items()}


def score(images: list[dict], regions: list, name: str, threshold: float, margin: float
          ) -> dict[str, float]:
    """Recall, replaced area share and regions per frame of class ``name`` at ``threshold``."""
    from sfmap_tools.redact import covered_share

    hits = marked = 0
    areas, counts = [], []
    for item, found in zip(images, regions):
        height, width = item["size"]
        kept = found.above(threshold)
        mask = np.zeros((height, width), bool)
        for x0, y0, x1, y1 in kept.with_margin(margin, width, height).tolist():
            mask[y0:y1, x0:x1] = True
        for obj in item["objects"]:
            if obj["class"] == name:
                marked += 1
                hits += covered_share(np.asarray(obj["box"], float), mask) >= COVERED
        areas.append(mask.mean())
        counts.append(len(kept))
    return {"threshold": threshold, "marked": marked,
            "recall": hits / marked if marked else float("nan"),
            "area_share": float(np.mean(areas)), "regions_per_frame": float(np.mean(counts))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    if not DATA.is_dir():
        print(f"skipped: {DATA} not present")
        return
    from sfmap_tools.redact import DEFAULT_THRESHOLDS
    from sfmap_tools.redact.redactor import DEFAULT_MARGIN

    images = json.loads(LABELS.read_text())["images"]
    found, times = detect_all(images)
    report: dict = {"frames": len(images), "ms_per_image": times, "curves": {}, "defaults": {}}
    for name in ("faces", "plates"):
        print(f"\n{name}: {sum(o['class'] == name for i in images for o in i['objects'])} "
              f"marked in {len(images)} frames, detector {times[name]:.0f} ms/image (median)")
        print(f"{'threshold':>9} {'recall':>7} {'area %':>7} {'regions/frame':>13}")
        rows = [score(images, found[name], name, t, DEFAULT_MARGIN) for t in THRESHOLDS]
        for row in rows:
            print(f"{row['threshold']:9.2f} {row['recall']:7.3f} {100 * row['area_share']:7.2f} "
                  f"{row['regions_per_frame']:13.1f}")
        report["curves"][name] = rows
        report["defaults"][name] = score(images, found[name], name, DEFAULT_THRESHOLDS[name],
                                         DEFAULT_MARGIN)
    print("\nsfmap --redact defaults (margin "
          f"{DEFAULT_MARGIN}): " + "; ".join(
              f"{n} @ {DEFAULT_THRESHOLDS[n]}: recall {r['recall']:.3f}, area "
              f"{100 * r['area_share']:.2f} %" for n, r in report["defaults"].items()))
    work = args.workdir or Path(tempfile.mkdtemp(prefix="redact-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    (work / "redact_bench.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {work / 'redact_bench.json'}")


if __name__ == "__main__":
    main()
