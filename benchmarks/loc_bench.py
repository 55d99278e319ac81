"""Localizer accuracy and latency, coarse and fine methods side by side.

    python benchmarks/loc_bench.py [--length 300] [--workdir DIR] [--only TEXT]
                                   [--local keypoints|dense]

Synthetic two-session street (``sfmap synth``, 512x384 at 5 Hz): session A is built into a map
(geo-referenced with its own GNSS through the pose graph; RTK-grade fixes, 5 cm, so that the
map's own error stays small), sparsified at Xi 0.4 and described (VLAD); session B's images
with its drifting odometry are the queries, its ground truth the reference. KITTI 06 (stereo
depth), KITTI 07 (monocular, depth from posed neighbours) and TUM fr2 desk (RGB-D) from
../shared/data when present: each map sparsified at Xi 0.4 (TUM: 0.7), the frames it dropped
as queries (KITTI 07: every second one; odometry: the dataset's poses), truth the dataset's
poses. Sparse maps of drives unlike the excerpts: KITTI 06 with every 2nd / 3rd frame and a
generated highway (2.5 m per frame), each also as a device copy (``sparsify --for-devices``,
queried with full-size images) and with depth from its own thinned left images (``densify``;
the highway: ``build --depth posed``).

For each method it prints the share of in-map queries (truth within 5 m of a map frame)
localized within 0.5 / 1 / 5 m (availability, horizontal), the coarse recall (retrieved frame
within 10 m), the median error of the fixes, and the per-query latency (median, p95) of each
stage and end to end, plus the peak RSS. Side by side: the coarse methods, PnP against the
factor graph, pycolmap's absolute pose on the same correspondences (the peer; skipped with a
message when pycolmap is missing), XFeat features and the LighterGlue matcher (skipped unless
``sfmap models export`` registered them); ``--only TEXT`` runs the methods whose name contains
TEXT. ``--redact`` adds each real case again with its map redacted (``sfmap recode --redact
faces,plates`` before describing, the queries as captured): availability and latency before
and after redaction side by side. ``--profile`` samples the stack while each method runs and
writes it, collapsed, as ``flame-<case>-<method>.txt`` (flamegraph.pl and speedscope draw it).
Writes JSON to the work folder.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import resource
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Self

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
REAL = {  # the real cases: where, how to build and sparsify, which query frames
    "KITTI 06": {"folder": DATA / "kitti" / "seq06_frames000-050_stereo", "format": "kitti",
                 "options": {}, "build": {}, "sparsify": {"xi": 0.4}, "step": 1},
    # The same drive with its left images only and dense depth from posed neighbours (sfmap
    # build --depth posed), keeping exactly the stereo map's frames: the same queries.
    "KITTI 06 (posed depth)": {"folder": DATA / "kitti" / "seq06_frames000-050_stereo",
                               "format": "kitti", "options": {"depth": "none"},
                               "build": {"depth": "posed"}, "frames_of": "KITTI 06",
                               "step": 1},
    # Monocular, dense depth from posed neighbours (plane sweep, sfmap_tools.depth.densify); the
    # valid-cells co-visibility denominator as for any depth that leaves cells invalid.
    "KITTI 07": {"folder": DATA / "kitti" / "seq07_frames000-159", "format": "kitti",
                 "options": {"poses": DATA / "kitti" / "groundtruth_poses_with_timestamps"
                             / "07.txt"},
                 "build": {"depth": "posed"}, "sparsify": {"xi": 0.4, "denominator": "valid"},
                 "step": 2},
    # Sparse maps of drives unlike the excerpts (issue 30): KITTI 06 with every 2nd and every
    # 3rd frame only (about 1.6 and 2.4 m apart, stereo depth), sparsified at Xi 0.4; every
    # frame the map lacks is a query.
    "KITTI 06 every 2nd": {"folder": DATA / "kitti" / "seq06_frames000-050_stereo",
                           "format": "kitti", "options": {}, "build": {},
                           "sparsify": {"xi": 0.4}, "step": 1, "every": 2},
    "KITTI 06 every 3rd": {"folder": DATA / "kitti" / "seq06_frames000-050_stereo",
                           "format": "kitti", "options": {}, "build": {},
                           "sparsify": {"xi": 0.4}, "step": 1, "every": 3},
    # A generated highway: 25 m/s at 10 Hz (2.5 m per frame), exact depth, the true poses
    # as the map's; Xi 0.4, the dropped frames as queries.
    "synthetic highway": {"folder": "highway", "format": "generic", "options": {},
                          "build": {}, "sparsify": {"xi": 0.4}, "step": 1},
    # The same sparse maps as a device carries them (sparsify --for-devices: 512 px JPEG
    # q40), queried with the camera's full-size images; and with depth from the thinned
    # frames' own images (left images only, sfmap densify), not from stereo.
    "KITTI 06 every 2nd, device copy": {"folder": DATA / "kitti" / "seq06_frames000-050_stereo",
                                        "format": "kitti", "options": {}, "build": {},
                                        "sparsify": {"xi": 0.4}, "step": 1, "every": 2,
                                        "devices": True},
    "KITTI 06 every 3rd, device copy": {"folder": DATA / "kitti" / "seq06_frames000-050_stereo",
                                        "format": "kitti", "options": {}, "build": {},
                                        "sparsify": {"xi": 0.4}, "step": 1, "every": 3,
                                        "devices": True},
    "synthetic highway, device copy": {"folder": "highway", "format": "generic", "options": {},
                                       "build": {}, "sparsify": {"xi": 0.4}, "step": 1,
                                       "devices": True},
    "KITTI 06 every 2nd, posed depth": {"folder": DATA / "kitti" / "seq06_frames000-050_stereo",
                                        "format": "kitti", "options": {"depth": "none"},
                                        "build": {}, "densify": True, "step": 1, "every": 2,
                                        "sparsify": {"xi": 0.4, "denominator": "valid"}},
    "KITTI 06 every 3rd, posed depth": {"folder": DATA / "kitti" / "seq06_frames000-050_stereo",
                                        "format": "kitti", "options": {"depth": "none"},
                                        "build": {}, "densify": True, "step": 1, "every": 3,
                                        "sparsify": {"xi": 0.4, "denominator": "valid"}},
    "synthetic highway, posed depth": {"folder": "highway", "format": "generic", "options": {},
                                       "build": {"depth": "posed"}, "step": 1,
                                       "sparsify": {"xi": 0.4, "denominator": "valid"}},
    # Indoor RGB-D, 50 frames over 0.35 m: every fix is within 0.5 m, the median says more.
    # Nearly every pair is co-visible; Xi 0.4 to 0.6 keep one frame, 0.7 keeps 23.
    "TUM fr2 desk": {"folder": DATA / "tum_fr2_desk", "format": "tum", "options": {},
                     "build": {}, "sparsify": {"xi": 0.7}, "step": 1},
}
SAS10 = {"retrieval": "sas", "sas_length": 10}
METHODS = {  # name: LocalizerConfig fields
    "single + PnP": {"retrieval": "single", "fgo_window": 1},
    "naive multi-frame + PnP": {"retrieval": "naive", "fgo_window": 1},
    "SAS(5) + PnP": {"retrieval": "sas", "sas_length": 5, "fgo_window": 1},
    "SAS(10) + PnP": {**SAS10, "fgo_window": 1},
    "SAS(10) + FGO(2)": {**SAS10, "fgo_window": 2},
    "SAS(10) + FGO(5)": {**SAS10, "fgo_window": 5},
    "SAS(10) + FGO(10)": {**SAS10, "fgo_window": 10},
    "SAS(10) + FGO(10), classic RANSAC": {**SAS10, "fgo_window": 10, "pnp_solver": "opencv"},
    # The same as before issue 30 (the baseline): features of the full-size image, OpenCV's
    # classic RANSAC, no prefetch.
    "SAS(10) + FGO(10), before issue 30": {**SAS10, "fgo_window": 10, "feature_scale": 1.0,
                                           "feature_max_side": None, "prefetch": 0,
                                           "pnp_solver": "opencv"},
    # The peer: pycolmap's LO-RANSAC absolute pose with refinement, same correspondences.
    "single + pycolmap": {"retrieval": "single", "fgo_window": 1, "pnp_solver": "pycolmap"},
    "SAS(10) + pycolmap": {**SAS10, "fgo_window": 1, "pnp_solver": "pycolmap"},
    # XFeat (sfmap models export xfeat) instead of SIFT for matching, SIFT VLAD retrieval.
    "XFeat: single + PnP": {"retrieval": "single", "fgo_window": 1, "features": "xfeat"},
    "XFeat: SAS(10) + FGO(10)": {**SAS10, "fgo_window": 10, "features": "xfeat"},
    # XFeat for matching and VLAD of the same XFeat descriptors (describe --local xfeat).
    "XFeat+VLAD-XFeat: single + PnP": {"retrieval": "single", "fgo_window": 1,
                                       "features": "xfeat"},
    "XFeat+VLAD-XFeat: SAS(10) + FGO(10)": {**SAS10, "fgo_window": 10, "features": "xfeat"},
    "XFeat+VLAD-XFeat: SAS(10) + FGO(10), 1024 matched": {**SAS10, "fgo_window": 10,
                                                          "features": "xfeat",
                                                          "max_features": 1024},
    # LighterGlue (sfmap models export lighterglue) instead of mutual nearest neighbours.
    "XFeat+VLAD-XFeat+LighterGlue: SAS(10) + FGO(10), 512": {
        **SAS10, "fgo_window": 10, "features": "xfeat", "matcher": "lighterglue",
        "max_features": 512},
    "XFeat+VLAD-XFeat+LighterGlue: SAS(10) + FGO(10), 1024": {
        **SAS10, "fgo_window": 10, "features": "xfeat", "matcher": "lighterglue",
        "max_features": 1024},
}
VLAD_XFEAT = "XFeat+VLAD-XFeat"


def available(features: str = "sift", pnp_solver: str = "opencv", matcher: str | None = None,
              **_: object) -> str | None:
    """Why a method cannot run here, or None."""
    if pnp_solver == "pycolmap":
        try:
            import pycolmap  # noqa: F401
        except ImportError:
            return "pycolmap is not installed (pip install pycolmap==4.2.1, the dev extra)"
    from sfmap_tools.describe.models import ModelError, load_model

    for name, kind in ((features, "local-features"), (matcher, "matcher")):
        if name in (None, "sift"):
            continue
        try:
            load_model(name, kind=kind)
        except ModelError as exc:
            return f"{exc} (sfmap models export {name})"
    return None


def synthetic_case(work: Path, length: float) -> tuple[Path, list]:
    import cv2

    from sfmap_format.geodesy import rebase_enu
    from sfmap_format.pose import pose_matrix, quat_xyzw_to_wxyz
    from sfmap_tools.build import build
    from sfmap_tools.curate.merge import sparsify_map
    from sfmap_tools.describe.descriptor_sets import describe_map
    from sfmap_tools.georef import GeorefOptions
    from sfmap_tools.synth import SynthConfig, generate

    scene = work / "scene"
    if not scene.exists():
        generate(scene, SynthConfig(length_m=length, sessions=2, seed=4, gnss_sigma_h_m=0.05,
                                    gnss_sigma_v_m=0.1, gnss_outlier_rate=0.0))
    datum = json.loads((scene / "scene.json").read_text())["datum"]
    origin = (datum["origin_lat_deg"], datum["origin_lon_deg"], datum["origin_height_m"])
    full, sparse, described = (work / f"syn-{k}.sfmap.h5" for k in ("a", "sparse", "map"))
    if not described.exists():
        build(scene / "session-a", full, georef=GeorefOptions(pose_graph=True, origin=origin),
              overwrite=True)
        sparsify_map(full, sparse, xi=0.4, overwrite=True)
        describe_map(sparse, described, local="keypoints", overwrite=True)
    folder = scene / "session-b"
    odometry = np.loadtxt(folder / "poses.txt")
    truth = np.loadtxt(folder / "groundtruth.txt")
    names = [line.split()[1] for line in (folder / "images.txt").read_text().splitlines()]
    t, _ = rebase_enu(truth[:, 1:4], np.tile(np.eye(3), (len(truth), 1, 1)), origin, origin)
    queries = []
    for row, position, name in zip(odometry, t, names):
        image = cv2.cvtColor(cv2.imread(str(folder / name)), cv2.COLOR_BGR2RGB)
        queries.append((image, int(row[0] * 1e9),
                        pose_matrix(row[1:4], quat_xyzw_to_wxyz(row[4:8])), position))
    return described, queries


def local_described(described: Path, local: str) -> Path:
    """The same sparse map described with VLAD over other local descriptors (``dense``,
    ``xfeat``; made once); the default map itself for ``keypoints``."""
    from sfmap_tools.describe.descriptor_sets import describe_map

    if local == "keypoints":
        return described
    target = described.with_name(described.name.replace("-map.", f"-{local}.", 1))
    if not target.exists():
        describe_map(described.with_name(described.name.replace("-map.", "-sparse.", 1)),
                     target, local=local, overwrite=True)
    return target


def redacted_map(work: Path, described: Path) -> Path:
    """The sparse map ``described`` was made from, recoded with faces and plates redacted
    and then described (so that the descriptors are those of the stored, redacted images)."""
    from sfmap_tools.common.recode import RecodeOptions, recode_map
    from sfmap_tools.describe.descriptor_sets import describe_map
    from sfmap_tools.redact import RedactOptions

    redacted = work / described.name.replace("-map.", "-redacted-raw.")
    target = work / described.name.replace("-map.", "-redacted.")
    if not target.exists():
        sparse = work / described.name.replace("-map.", "-sparse.")
        recode_map(sparse, redacted, RecodeOptions(redact=RedactOptions()), overwrite=True)
        describe_map(redacted, target, local="keypoints", overwrite=True)
    return target


def real_case(work: Path, name: str) -> tuple[Path, list] | None:
    """A real sample as map and queries: built, sparsified (Xi 0.4 unless the case says
    otherwise) and described; the frames
    sparsification dropped (every ``step``-th of them) are the queries, their original images
    read again through the importer, the dataset's poses as odometry and truth."""
    import cv2

    from sfmap_format import Datum, open_map
    from sfmap_tools.build import build
    from sfmap_tools.common.recode import RecodeOptions
    from sfmap_tools.curate.merge import sparsify_map
    from sfmap_tools.depth.densify import densify_map
    from sfmap_tools.describe.descriptor_sets import describe_map
    from sfmap_tools.importers import IMPORTERS, importer_options

    case = dict(REAL[name])
    if case.get("devices"):
        case["sparsify"] = {**case["sparsify"], "images": RecodeOptions.for_devices()}
    if case["folder"] == "highway":
        case["folder"] = highway_session(work)
    if not case["folder"].is_dir():
        print(f"skipped {name}: {case['folder']} not present")
        return None
    stem = re.sub(r"[^a-z0-9()]+", "", name.lower())
    full, sparse, described = (work / f"{stem}-{k}.sfmap.h5" for k in ("full", "sparse", "map"))
    if not described.exists():
        build(case["folder"], full, datum=Datum.local(), format=case["format"], overwrite=True,
              importer_options=case["options"], **case["build"])
        if "frames_of" in case:
            same_frames(full, sparse, work / f"{case['frames_of'].lower().replace(' ', '')}"
                                          "-sparse.sfmap.h5")
        elif "every" in case:  # the drive as a camera every k-th frame would have seen it
            thinned = work / f"{stem}-thinned.sfmap.h5"
            with open_map(full) as everything:
                ids = set(everything.frames.frame_id[::case["every"]])
            keep_frames(full, thinned, ids)
            if case.get("densify"):  # depth from the thinned frames' own images
                densify_map(thinned, work / f"{stem}-dense.sfmap.h5", overwrite=True)
                thinned = work / f"{stem}-dense.sfmap.h5"
            sparsify_map(thinned, sparse, overwrite=True, **case["sparsify"])
        else:
            sparsify_map(full, sparse, overwrite=True, **case["sparsify"])
        describe_map(sparse, described, local="keypoints", overwrite=True)
    images = {f.name: f.image_path for f in
              IMPORTERS[case["format"]].load(
                  case["folder"], importer_options(case["format"], case["options"])).frames}
    with open_map(full) as everything, open_map(sparse) as kept:
        in_map = set(kept.frames.frame_id)
        dropped = [i for i in range(len(everything))
                   if everything.frames.frame_id[i] not in in_map][::case["step"]]
        queries = []
        for i in dropped:
            frame = everything.frame(i)
            image = cv2.imread(str(images[frame.frame_id]), cv2.IMREAD_COLOR)
            queries.append((cv2.cvtColor(image, cv2.COLOR_BGR2RGB), frame.timestamp_ns,
                            frame.T_world_cam, frame.t_world_cam))
    return described, queries


def highway_session(work: Path) -> Path:
    """The generated highway's session folder (made once), its true poses as its poses."""
    from sfmap_tools.synth import SynthConfig, generate

    scene = work / "highway"
    if not scene.exists():
        generate(scene, SynthConfig(length_m=600, sessions=1, rate_hz=10.0, speed_mps=25.0,
                                    seed=11, gnss_sigma_h_m=0.05, gnss_sigma_v_m=0.1,
                                    gnss_outlier_rate=0.0))
        session = scene / "session-a"
        shutil.copy(session / "groundtruth.txt", session / "poses.txt")
    return scene / "session-a"


def same_frames(full: Path, output: Path, like: Path) -> None:
    """``full`` reduced to the frames (by id) of the map ``like``."""
    from sfmap_format import open_map

    with open_map(like) as reference:
        keep_frames(full, output, set(reference.frames.frame_id))


def keep_frames(full: Path, output: Path, wanted: set) -> None:
    """``full`` reduced to the frames whose ids are in ``wanted``."""
    from sfmap_format import open_map
    from sfmap_format.convert import copy_frames, writer_like

    with open_map(full) as source, writer_like(source, output, overwrite=True,
                                               keep_identity=False) as writer:
        copy_frames(source, writer, [i for i, f in enumerate(source.frames.frame_id)
                                     if f in wanted])


def evaluate(map_path: Path, queries: list, settings: dict, rate_hz: float | None = None
             ) -> dict:
    """Localize ``queries`` back to back, or paced as a camera at ``rate_hz`` delivers them
    (the next image arrives 1/rate after the previous one; a late answer is not waited for)."""
    import time

    from sfmap_tools.localize import Localizer, LocalizerConfig

    errors, recall, timings = [], [], []
    config = LocalizerConfig(**settings)
    with Localizer.from_map(map_path, config) as localizer:
        centres = localizer.index.centres
        due = time.perf_counter()
        for image, stamp, odometry, truth in queries:
            if rate_hz:
                time.sleep(max(0.0, due - time.perf_counter()))
                due = max(due, time.perf_counter()) + 1.0 / rate_hz
            result = localizer.localize(image, stamp, odometry)
            timings.append(result.timings_ms)
            if np.linalg.norm(centres - truth, axis=1).min() > 5:
                continue
            retrieved = localizer.map.frame(result.retrieved_frame_id).t_world_cam \
                if result.retrieved_frame_id else None
            recall.append(retrieved is not None and np.linalg.norm(retrieved - truth) < 10)
            errors.append(np.inf if result.T_world_cam is None
                          else float(np.linalg.norm(result.T_world_cam[:2, 3] - truth[:2])))
    e = np.array(errors)
    stages = sorted({k for t in timings for k in t})
    latency = {k: (float(np.median([t[k] for t in timings if k in t])),
                   float(np.percentile([t[k] for t in timings if k in t], 95))) for k in stages}
    fixed = e[np.isfinite(e)]
    return {"queries_on_map": len(e), "availability_0.5m": float(np.mean(e < 0.5)),
            "median_error_m": float(np.median(fixed)) if len(fixed) else None,
            "availability_1m": float(np.mean(e < 1)), "availability_5m": float(np.mean(e < 5)),
            "recall_10m": float(np.mean(recall)), "latency_ms": latency}


class StackSampler:
    """Samples the calling thread's Python stack every ``interval_s`` from a helper thread;
    :meth:`write` saves the counts in the collapsed format flame-graph tools read (one
    ``outer;inner;leaf count`` line per stack)."""

    def __init__(self, interval_s: float = 0.005) -> None:
        import collections
        import threading

        self.interval_s, self.samples = interval_s, 0
        self.counts: collections.Counter[str] = collections.Counter()
        self._target = threading.get_ident()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import sys

        while not self._stop.wait(self.interval_s):
            frame = sys._current_frames().get(self._target)
            names = []
            while frame is not None:
                code = frame.f_code
                names.append(f"{Path(code.co_filename).stem}.{code.co_name}")
                frame = frame.f_back
            self.counts[";".join(reversed(names))] += 1
            self.samples += 1

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def write(self, path: Path) -> None:
        path.write_text("".join(f"{stack} {n}\n" for stack, n in self.counts.most_common()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--length", type=float, default=300.0)
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--fresh", action="store_true", help="rebuild the maps")
    parser.add_argument("--only", default="", help="run the methods whose name contains this")
    parser.add_argument("--cases", default="", help="run the real cases whose name contains "
                        "this (the synthetic one only when it matches too)")
    parser.add_argument("--local", default="keypoints", choices=("keypoints", "dense"),
                        help="the maps' VLAD input (sfmap describe --local)")
    parser.add_argument("--profile", action="store_true",
                        help="sample the main thread's stack every 5 ms while each method runs "
                             "and write them, collapsed, to the work folder (flamegraph.pl or "
                             "speedscope draw them)")
    parser.add_argument("--redact", action="store_true",
                        help="also each real case with its map's faces and plates redacted")
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="loc-bench-"))
    if args.fresh and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    cases = {"synthetic": synthetic_case(work, args.length)} if args.cases in "synthetic" \
        else {}
    for name in REAL:
        if args.cases not in name:
            continue
        found = real_case(work, name)
        if found is not None:
            cases[name] = found
            if args.redact:
                cases[f"{name} (redacted map)"] = (redacted_map(work, found[0]), found[1])
    report = {}
    for case, (map_path, queries) in cases.items():
        print(f"\n{case}: {len(queries)} queries")
        print(f"{'method':50} {'on map':>6} {'<0.5m':>6} {'<1m':>6} {'<5m':>6} {'R@10m':>6} "
              f"{'med. m':>6} {'median ms':>9} {'p95 ms':>7}")
        report[case] = {}
        for name, settings in METHODS.items():
            if args.only not in name:
                continue
            missing = available(**settings)
            if missing:
                print(f"{name:50} skipped: {missing}")
                continue
            target = local_described(map_path, "xfeat" if name.startswith(VLAD_XFEAT)
                                     else args.local)
            sampler = StackSampler() if args.profile else None
            with sampler or contextlib.nullcontext():
                row = evaluate(target, queries, settings)
            if sampler is not None:
                flame = work / re.sub(r"[^A-Za-z0-9.-]+", "_", f"flame-{case}-{name}.txt")
                sampler.write(flame)
                print(f"  {name}: stacks of {sampler.samples} samples -> {flame}")
            report[case][name] = row
            median, p95 = row["latency_ms"]["total"]
            print(f"{name:50} {row['queries_on_map']:6d} {row['availability_0.5m']:6.3f} "
                  f"{row['availability_1m']:6.3f} {row['availability_5m']:6.3f} "
                  f"{row['recall_10m']:6.3f} {row['median_error_m'] or np.nan:6.3f} "
                  f"{median:9.1f} {p95:7.1f}")
        for name in ("SAS(10) + FGO(10)", "XFeat: SAS(10) + FGO(10)",
                     f"{VLAD_XFEAT}: SAS(10) + FGO(10)",
                     f"{VLAD_XFEAT}+LighterGlue: SAS(10) + FGO(10), 512"):
            if name in report[case]:
                stages = report[case][name]["latency_ms"]
                parts = sum(v[0] for k, v in stages.items() if k != "total") or 1.0
                print(f"  {name} stages (median / p95 ms, share of the stages' medians): "
                      + ", ".join(f"{k} {v[0]:.1f}/{v[1]:.1f}"
                                  + ("" if k == "total" else f" {100 * v[0] / parts:.0f} %")
                                  for k, v in stages.items()))
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak RSS {rss:.0f} MB")
    report["peak_rss_mb"] = rss
    target = work / ("loc_bench-partial.json" if args.only else "loc_bench.json")
    target.write_text(json.dumps(report, indent=2) + "\n")
    print(f"JSON: {target}")


if __name__ == "__main__":
    main()
