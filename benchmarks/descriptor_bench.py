"""Global descriptors on real cross-temporal data: the VLAD default against alternatives.

    python benchmarks/descriptor_bench.py [--workdir DIR]

Real data from ../shared/data. Queries: the 7-Scenes "stairs" test sessions (seq-01, seq-04),
recorded at other times than the mapping sessions (seq-02, seq-03) that are in the database,
in one world frame, so the truth is known. Distractors in the database: every other real image
set there (KITTI 06 and 07 left images, TUM fr2 desk, OpenSfM Lund). Each VLAD is fitted on
the database images only, as ``sfmap describe`` fits it on the map's own images.

Per descriptor: place recall@1 (the top hit is a stairs frame, not a distractor), the mean
distance from the query's true position to the top stairs hit (against the nearest mapping
frame's, the best any descriptor can do: consecutive frames of a session are nearly alike, so
this says which session it picked), the mean
similarity of the best stairs frame and of the best distractor and their margin (how well the
descriptor separates the place from unrelated images), and the time per image. Descriptors:
VLAD over SIFT keypoints, VLAD over dense SIFT (the default), and when ``sfmap models export``
has registered them, VLAD over XFeat and XFeat-GeM. Writes JSON to the work folder.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
STAIRS = DATA / "7scenes_stairs" / "microsoft" / "stairs"
DISTRACTORS = {
    "KITTI 06": (DATA / "kitti" / "seq06_frames000-050_stereo" / "image_l", "*.png"),
    "KITTI 07": (DATA / "kitti" / "seq07_frames000-159", "**/*.png"),
    "TUM fr2 desk": (DATA / "tum_fr2_desk" / "rgb", "*.png"),
    "Lund": (DATA / "opensfm_geotagged" / "lund" / "images", "*.jpg"),
}


def read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise SystemExit(f"{path}: unreadable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def stairs_frames(sessions: list[str]) -> list[tuple[Path, np.ndarray]]:
    """(colour image, camera position) of the named 7-Scenes sessions."""
    frames = []
    for session in sessions:
        for image in sorted((STAIRS / session).glob("frame-*.color.jpg")):
            pose = np.loadtxt(str(image).replace(".color.jpg", ".pose.txt"))
            frames.append((image, pose[:3, 3]))
    return frames


def distractor_images() -> dict[str, list[Path]]:
    found = {}
    for name, (folder, pattern) in DISTRACTORS.items():
        paths = sorted(folder.glob(pattern)) if folder.is_dir() else []
        if paths:
            found[name] = paths
        else:
            print(f"distractors {name}: {folder} not present, left out")
    return found


def descriptors() -> dict[str, Callable[[list[Path]], Callable[[np.ndarray], np.ndarray]]]:
    """name -> fit(database images) -> describe(image)."""
    from sfmap_tools.describe import vlad
    from sfmap_tools.describe.models import ModelError, load_model

    def fitted(settings: vlad.VladSettings, extractor=None):
        def fit(paths: list[Path]):
            model, _ = vlad.fit_vlad((read_rgb(p) for p in paths), (read_rgb(p) for p in paths),
                                     clusters=64, dim=128, settings=settings,
                                     extractor=extractor)
            return model.describe
        return fit

    found = {"VLAD SIFT keypoints": fitted(vlad.VladSettings(local="keypoints")),
             "VLAD dense SIFT (the default)": fitted(vlad.VladSettings(local="dense"))}
    try:
        xfeat = load_model("xfeat", kind="local-features")
        found["VLAD XFeat"] = fitted(vlad.VladSettings(local="xfeat",
                                                       model_identity=xfeat.identity), xfeat)
    except ModelError as exc:
        print(f"VLAD XFeat left out: {exc}")
    try:
        gem = load_model("xfeat-gem", kind="global")
        found["XFeat-GeM"] = lambda paths: gem.describe
    except ModelError as exc:
        print(f"XFeat-GeM left out: {exc}")
    return found


def evaluate(describe: Callable[[np.ndarray], np.ndarray], mapping, queries,
             distractors: list[Path]) -> dict[str, float]:
    started = time.perf_counter()
    place = np.stack([describe(read_rgb(p)) for p, _ in mapping])
    other = np.stack([describe(read_rgb(p)) for p in distractors])
    query = np.stack([describe(read_rgb(p)) for p, _ in queries])
    per_image = (time.perf_counter() - started) / (len(place) + len(other) + len(query))
    place_sim, other_sim = query @ place.T, query @ other.T
    best_place, best_other = place_sim.max(axis=1), other_sim.max(axis=1)
    positions = np.stack([t for _, t in mapping])
    distances = np.stack([np.linalg.norm(positions - t, axis=1) for _, t in queries])
    top_is_place = best_place > best_other
    picked = distances[np.arange(len(queries)), place_sim.argmax(axis=1)]
    return {"place_recall_at_1": float(top_is_place.mean()),
            "top_stairs_hit_distance_m": float(picked.mean()),
            "nearest_possible_distance_m": float(distances.min(axis=1).mean()),
            "same_place_similarity": float(best_place.mean()),
            "best_distractor_similarity": float(best_other.mean()),
            "margin": float((best_place - best_other).mean()),
            "ms_per_image": per_image * 1e3}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    if not STAIRS.is_dir():
        raise SystemExit(f"skipped: {STAIRS} not present (see ../shared/data/README.md)")
    work = args.workdir or Path(tempfile.mkdtemp(prefix="descriptor-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    mapping = stairs_frames(["seq-02", "seq-03"])
    queries = stairs_frames(["seq-01", "seq-04"])
    groups = distractor_images()
    distractors = [p for paths in groups.values() for p in paths]
    print(f"database: {len(mapping)} stairs frames (seq-02, seq-03) + {len(distractors)} "
          f"distractors ({', '.join(f'{k} {len(v)}' for k, v in groups.items())}); "
          f"queries: {len(queries)} stairs frames (seq-01, seq-04)")
    print(f"{'descriptor':30} {'place R@1':>9} {'hit m':>6} {'best m':>6} {'same':>6} "
          f"{'distr.':>6} {'margin':>7} {'ms/img':>7}")
    report = {"database_frames": len(mapping) + len(distractors), "queries": len(queries)}
    for name, fit in descriptors().items():
        row = evaluate(fit([p for p, _ in mapping] + distractors), mapping, queries,
                       distractors)
        report[name] = row
        print(f"{name:30} {row['place_recall_at_1']:9.2f} "
              f"{row['top_stairs_hit_distance_m']:6.2f} {row['nearest_possible_distance_m']:6.2f} "
              f"{row['same_place_similarity']:6.3f} {row['best_distractor_similarity']:6.3f} "
              f"{row['margin']:7.3f} {row['ms_per_image']:7.1f}")
    (work / "descriptor_bench.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"JSON: {work / 'descriptor_bench.json'}")


if __name__ == "__main__":
    main()
