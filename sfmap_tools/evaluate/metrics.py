"""Localization metrics (``sfmap eval``): results CSV against ground-truth poses.

Association: each result row takes the ground-truth pose nearest in time within ``tolerance_s``
(never exact float keys), or, with ``match_by="name"``, the pose of the same image file name
(ground truth read by an importer or from 7-Scenes pose files); rows without one are counted as
unmatched. Frames: results carry latitude/longitude/height when the map is geo-referenced;
ground truth is ENU at ``gt_origin``, so both meet in that ENU frame. Without ``gt_origin`` the
results' map-frame positions (``t_x, t_y, t_z``) are compared directly (a local map whose frame
is the truth's).

Horizontal means the plane of :mod:`sfmap_tools.georef.horizontal`: ENU's east-north when the
comparison is in ENU (``gt_origin``), else the ground truth's own horizontal plane (its cameras'
up axis, its principal plane, or ``up``); the output names the plane used.

Metrics (horizontal error by default, 3-D with ``three_d``): availability within 0.5 / 1 /
5 m over all matched rows (a row without a pose counts as unavailable); RMSE over the rows under
5 m (the paper's fine-stage filter); median and 95th percentile over the rows with a pose;
heading error (camera axis, degrees); the share of rows per status. With the map, the coarse
recall: the retrieved frame within 5 / 10 / 20 m of the truth, and the RMSE of retrieval
distance under 100 m (the paper's coarse filter).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfmap_format import SfMap
from sfmap_format.geodesy import geodetic2enu, rebase_enu
from sfmap_format.pose import pose_matrix, quat_wxyz_to_matrix, quat_xyzw_to_wxyz

from ..common.textio import frame_number_times, read_numeric
from ..georef.horizontal import ENU, HorizontalPlane, horizontal_plane
from ..importers.kitti import kitti_pose_rows
from ..importers.tum import associate

__all__ = ["MATCH_MODES", "GroundTruth", "evaluate_results", "plot_evaluation",
           "read_ground_truth", "read_results", "results_scale"]

THRESHOLDS_M = (0.5, 1.0, 5.0)
RECALL_M = (5.0, 10.0, 20.0)


@dataclass(frozen=True)
class GroundTruth:
    times_s: NDArray[np.float64]
    T_world_cam: NDArray[np.float64]   # (N, 4, 4)
    #: Image file names of the poses, when the source knows them (importer formats).
    names: tuple[str, ...] | None = None
    #: What reading had to assume (e.g. KITTI times at 10 Hz).
    warnings: tuple[str, ...] = ()


def read_ground_truth(path: Path, fmt: str = "tum", times: Path | None = None) -> GroundTruth:
    """TUM rows (``t x y z qx qy qz qw``, camera-to-world), KITTI 3x4 rows with a times file,
    a 7-Scenes sequence folder of ``frame-*.pose.txt`` matrices (with image names), or the
    poses of any importer format (a source folder: generic, colmap, kapture, ...), which
    also gives each pose's image name."""
    if fmt == "tum":
        table = read_numeric(path, 8)
        q = quat_xyzw_to_wxyz(table[:, 4:8])
        return GroundTruth(table[:, 0], pose_matrix(table[:, 1:4],
                                                    q / np.linalg.norm(q, axis=1)[:, None]))
    if fmt == "7scenes":
        return _seven_scenes_truth(path)
    if fmt == "kitti":
        return _kitti_truth(path, times)
    from ..importers import IMPORTERS

    if fmt in IMPORTERS:  # any importer's pose source, with its image names
        dataset = IMPORTERS[fmt].load(path)
        frames = list(dataset.frames)
        if not frames:
            raise ValueError(f"{path}: no poses")
        return GroundTruth(np.array([f.timestamp_ns / 1e9 for f in frames]),
                           np.stack([np.asarray(f.T_world_cam, float) for f in frames]),
                           tuple(Path(f.image_path).name for f in frames))
    raise ValueError(f"unknown ground-truth format {fmt!r}; use tum, kitti, 7scenes or an "
                     f"importer format ({', '.join(IMPORTERS)})")


SEVEN_SCENES_HZ = 30.0


def _kitti_truth(path: Path, times: Path | None) -> GroundTruth:
    """KITTI rows (a poses file, or a sequence folder with ``poses.txt`` / ``poses/XX.txt``):
    row n is frame ``n`` (``%06d.png``), timed by ``times`` or the ``times.txt`` beside the
    poses or in the folder, else at 10 Hz with a warning (the rule of every KITTI reader)."""
    path = Path(path)
    if path.is_dir():
        candidates = [path / "poses.txt", *sorted((path / "poses").glob("*.txt"))]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise ValueError(f"{path}: a KITTI folder needs poses.txt or poses/XX.txt "
                             "(3x4 camera-to-world rows); or give the poses file itself")
        folder, path = path, found
    elif path.is_file():
        folder = path.parent
    else:
        raise ValueError(f"{path}: KITTI ground truth not found (a poses file or a sequence "
                         "folder)")
    T = kitti_pose_rows(path)
    if times is not None and not Path(times).is_file():
        raise ValueError(f"{times}: KITTI times file not found (one time in seconds per row)")
    times_file = Path(times) if times is not None else next(
        (f for f in (path.parent / "times.txt", folder / "times.txt") if f.is_file()), None)
    numbers = list(range(len(T)))
    stamps, warnings = frame_number_times(numbers, times_file)
    if times_file is not None and len(read_numeric(times_file, (1, 13))) != len(T):
        raise ValueError(f"{times_file}: {len(read_numeric(times_file, (1, 13)))} times for "
                         f"{len(T)} poses in {path}")
    return GroundTruth(stamps, T, tuple(f"{n:06d}.png" for n in numbers),
                       tuple(f"{path}: {w}" for w in warnings))


def _seven_scenes_truth(folder: Path) -> GroundTruth:
    """A 7-Scenes sequence folder: ``frame-NNNNNN.pose.txt`` (4 x 4 camera-to-world, metres)
    per ``frame-NNNNNN.color.png|jpg``; times are the frame number at the Kinect's 30 Hz."""
    poses = sorted(Path(folder).glob("frame-*.pose.txt"))
    if not poses:
        raise ValueError(f"{folder}: no frame-*.pose.txt files (a 7-Scenes sequence folder)")
    matrices, numbers, names = [], [], []
    for pose in poses:
        stem = pose.name[:-len(".pose.txt")]
        try:
            T = np.loadtxt(pose, dtype=np.float64).reshape(4, 4)
            number = int(stem.split("-", 1)[1])
        except ValueError as exc:
            raise ValueError(f"{pose}: not a 4 x 4 pose matrix ({exc})") from None
        if not np.all(np.isfinite(T)) or not np.allclose(T[3], (0, 0, 0, 1)):
            raise ValueError(f"{pose}: the last row must be 0 0 0 1 and every value finite")
        image = next((f"{stem}.color.{e}" for e in ("png", "jpg")
                      if (pose.parent / f"{stem}.color.{e}").exists()), f"{stem}.color.png")
        matrices.append(T)
        numbers.append(number)
        names.append(image)
    return GroundTruth(np.array(numbers) / SEVEN_SCENES_HZ, np.stack(matrices), tuple(names))


def read_results(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as stream:
        rows = list(csv.DictReader(stream))
    if not rows or "timestamp_ns" not in rows[0] or "status" not in rows[0]:
        raise ValueError(f"{path}: not an sfmap localize results CSV (timestamp_ns, status, ...)")
    return rows


def _number(row: dict[str, str], key: str) -> float:
    value = row.get(key, "")
    return float(value) if value not in ("", None) else np.nan


MATCH_MODES = ("auto", "time", "name")


def results_scale(rows: list[dict[str, str]], sfmap: SfMap | None,
                  gt_origin: tuple[float, float, float] | None,
                  unit_m: float | None) -> float | None:
    """Metres per unit of the positions compared, or None when unknown (errors then stay in
    map units): ``unit_m`` when given; 1 in ENU (``gt_origin``) or on a metric map (``sfmap``,
    else the ``scale`` column sfmap localize writes); None on a map of unknown scale."""
    if unit_m is not None:
        return unit_m
    if gt_origin is not None:
        return 1.0
    if sfmap is not None:
        return 1.0 if sfmap.datum.is_metric else None
    recorded = {r.get("scale") for r in rows} - {None, ""}
    return None if "unknown" in recorded else 1.0


def _pairing(rows: list[dict[str, str]], truth: GroundTruth, tolerance_s: float,
             match_by: str) -> tuple[NDArray[np.intp], str, str | None]:
    """Ground-truth row of each result (-1: none), how it was paired, and a warning when
    pairing by time and by image name disagree (times made up from name order on one side
    pair different frames)."""
    if match_by not in MATCH_MODES:
        raise ValueError(f"match_by must be one of {', '.join(MATCH_MODES)}, not {match_by!r}")
    by_time = associate(np.array([int(r["timestamp_ns"]) / 1e9 for r in rows]),
                        truth.times_s, tolerance_s)
    names = [r.get("image", "") for r in rows]
    if truth.names is None or not all(names):
        if match_by == "name":
            raise ValueError("matching by image name needs ground truth with image names "
                             "(an importer format) and results with an image column")
        return by_time, "time", None
    # By stem: 000042.png and 000042.jpg are the same frame.
    stems = {Path(name).stem: k for k, name in enumerate(truth.names)}
    by_name = np.array([stems.get(Path(name).stem, -1) for name in names])
    both = (by_name >= 0) & (by_time >= 0)
    differ = int((by_name[both] != by_time[both]).sum())
    if match_by == "auto":
        match_by = "name" if differ or (by_name >= 0).sum() > (by_time >= 0).sum() else "time"
    warning = None
    if differ:
        warning = (f"pairing by time and by image name disagree on {differ} of {int(both.sum())} "
                   f"rows (times made up from name order or another rate on one side?): "
                   f"paired by {match_by}" + ("" if match_by == "name" else
                                              "; --match-by name pairs the same images"))
    return (by_name if match_by == "name" else by_time), match_by, warning


def evaluate_results(rows: list[dict[str, str]], truth: GroundTruth, *,
                     gt_origin: tuple[float, float, float] | None = None,
                     sfmap: SfMap | None = None, tolerance_s: float = 0.05,
                     three_d: bool = False, on_map_m: float | None = None,
                     match_by: str = "auto", up: tuple[float, float, float] | None = None,
                     unit_m: float | None = None) -> dict[str, Any]:
    """The metrics of one results table (see the module docstring). ``on_map_m`` keeps only
    the queries whose true position is within that distance of a map frame (needs the map):
    queries off the mapped road cannot be localized and would only dilute the figures.
    ``up`` is the ground truth frame's up axis when it is not ENU (else estimated).
    ``match_by``: ``auto`` pairs by image name when both sides have names and time pairing
    disagrees with it, else by time. ``unit_m``: metres per map unit (see
    :func:`results_scale`); on a map of unknown scale without it the thresholds and errors
    are in map units and the keys end in ``u`` instead of ``m`` (``0.5u``, ``median_u``)."""
    plane = ENU if gt_origin is not None and up is None else horizontal_plane(
        truth.T_world_cam, geodetic=False, up=up)
    scale = results_scale(rows, sfmap, gt_origin, unit_m)
    suffix = "m" if scale is not None else "u"
    index, paired_by, pairing_warning = _pairing(rows, truth, tolerance_s, match_by)
    matched = index >= 0
    off_map = 0
    if on_map_m is not None:
        if sfmap is None:
            raise ValueError("restricting to queries on the map needs the map")
        if scale is None:
            raise ValueError("the map's scale is unknown: --on-map is in metres, give the "
                             "metres per map unit (--unit-m)")
        centres = _map_positions(sfmap, gt_origin)
        near = np.array([j >= 0 and np.linalg.norm(centres - truth.T_world_cam[j, :3, 3],
                                                   axis=1).min() * scale <= on_map_m
                         for j in index])
        off_map = int((matched & ~near).sum())
        matched &= near
    T_gt = truth.T_world_cam[index[matched]]
    chosen = [r for r, ok in zip(rows, matched) if ok]
    if gt_origin is not None:
        lat = np.array([_number(r, "lat_deg") for r in chosen])
        lon = np.array([_number(r, "lon_deg") for r in chosen])
        h = np.array([_number(r, "height_m") for r in chosen])
        estimate = geodetic2enu(lat, lon, h, *gt_origin)
    else:
        estimate = np.array([[_number(r, f"t_{a}") for a in "xyz"] for r in chosen])
    estimate = estimate.reshape(-1, 3)
    difference = estimate - T_gt[:, :3, 3]
    error = np.linalg.norm(difference if three_d else plane.project(difference), axis=1)
    error = error * (scale or 1.0)
    has_pose = np.isfinite(error)
    filled = np.where(has_pose, error, np.inf)
    statuses: dict[str, int] = {}
    for r in chosen:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    heading = _estimated_heading(chosen, plane, gt_origin is not None)
    gt_heading = plane.heading_deg(T_gt[:, :3, 2])
    heading_error = np.abs((heading - gt_heading + 180) % 360 - 180)
    fine = filled < 5.0
    out: dict[str, Any] = {
        "rows": len(rows), "matched": int(matched.sum()),
        "unmatched": int((~matched).sum()) - off_map, "off_map": off_map,
        "paired_by": paired_by, "pairing_warning": pairing_warning,
        "unit": "m" if scale is not None else "map units",
        "with_pose": int(has_pose.sum()),
        "statuses": {k: v / max(len(chosen), 1) for k, v in sorted(statuses.items())},
        "availability": {f"{t:g}{suffix}": float(np.mean(filled < t)) if len(filled) else None
                         for t in THRESHOLDS_M},
        f"rmse_under_5{suffix}": (float(np.sqrt(np.mean(filled[fine] ** 2))) if fine.any()
                                  else None),
        f"median_{suffix}": float(np.median(error[has_pose])) if has_pose.any() else None,
        f"p95_{suffix}": float(np.percentile(error[has_pose], 95)) if has_pose.any() else None,
        "heading_median_deg": (float(np.nanmedian(heading_error))
                               if np.isfinite(heading_error).any() else None),
        f"error_{suffix}": filled.tolist(),
        "truth_xy": plane.project(T_gt[:, :3, 3]).tolist(),
        "horizontal_plane": None if three_d else plane.to_dict(),
    }
    if sfmap is not None:
        out.update(_coarse(chosen, T_gt, sfmap, gt_origin, plane, scale, suffix))
    return out


def _estimated_heading(rows: list[dict[str, str]], plane: HorizontalPlane, geodetic: bool
                       ) -> NDArray[np.float64]:
    """Heading of each result's camera axis: the CSV's (from north) in ENU, else from its
    quaternion in the ground truth's plane."""
    if geodetic:
        return np.array([_number(r, "heading_deg") for r in rows])
    q = np.array([[_number(r, f"q_{a}") for a in "wxyz"] for r in rows]).reshape(-1, 4)
    known = np.isfinite(q).all(axis=1)
    axes = np.full((len(q), 3), np.nan)
    if known.any():
        axes[known] = quat_wxyz_to_matrix(q[known])[..., :, 2]
    return plane.heading_deg(axes)


def _map_positions(sfmap: SfMap, gt_origin: tuple[float, float, float] | None
                   ) -> NDArray[np.float64]:
    """Map frame positions in the ground truth's frame."""
    positions = sfmap.frames.t_world_cam
    if gt_origin is not None and sfmap.datum.is_geodetic:
        positions, _ = rebase_enu(positions, np.tile(np.eye(3), (len(positions), 1, 1)),
                                  sfmap.datum.origin, gt_origin)
    return positions


def _coarse(rows: list[dict[str, str]], T_gt: NDArray[np.float64], sfmap: SfMap,
            gt_origin: tuple[float, float, float] | None, plane: HorizontalPlane,
            scale: float | None, suffix: str) -> dict[str, Any]:
    positions = plane.project(_map_positions(sfmap, gt_origin))
    truth = plane.project(T_gt[:, :3, 3])
    ids = {str(f): i for i, f in enumerate(sfmap.frames.frame_id)}
    distance = np.array([np.linalg.norm(positions[ids[r["retrieved_frame_id"]]] - t)
                         if r.get("retrieved_frame_id") in ids
                         else np.inf for r, t in zip(rows, truth)]) * (scale or 1.0)
    near = distance < 100
    return {"recall": {f"{t:g}{suffix}": float(np.mean(distance < t)) for t in RECALL_M},
            f"retrieval_rmse_under_100{suffix}": (float(np.sqrt(np.mean(distance[near] ** 2)))
                                                  if near.any() else None)}


def plot_evaluation(results: dict[str, dict[str, Any]], output: Path,
                    overwrite: bool = False) -> Path:
    """Three panels: the error CDF of each results table with the thresholds marked, the error
    along the (true) trajectory of the first table, and availability per table as bars."""
    from .plots import require_matplotlib, save_png

    plt = require_matplotlib()
    first_name, first = next(iter(results.items()))
    suffix, unit = ("m", "m") if first.get("unit", "m") == "m" else ("u", "map units")
    figure, (cdf, track, bars) = plt.subplots(1, 3, figsize=(17, 4.8))
    for name, metrics in results.items():
        error = np.sort(np.asarray(metrics[f"error_{suffix}"], float))
        shares = np.arange(1, len(error) + 1) / max(len(error), 1)
        cdf.step(np.where(np.isfinite(error), error, 1e3), shares, where="post",
                 label=Path(name).name)
    for t in THRESHOLDS_M:
        cdf.axvline(t, color="grey", linestyle=":", linewidth=1)
    cdf.set(xscale="log", xlim=(0.01, 20), ylim=(0, 1), xlabel=f"horizontal error ({unit})",
            ylabel="share of queries", title="error CDF")
    cdf.grid(True, alpha=0.3)
    cdf.legend(loc="lower right", fontsize=8)
    xy = np.asarray(first["truth_xy"], float).reshape(-1, 2)
    error = np.asarray(first[f"error_{suffix}"], float)
    fixed = np.isfinite(error)
    track.scatter(xy[~fixed, 0], xy[~fixed, 1], marker="x", color="red", s=14, label="no pose")
    points = track.scatter(xy[fixed, 0], xy[fixed, 1], c=np.clip(error[fixed], 0, 1),
                           cmap="viridis", s=10, vmin=0, vmax=1)
    figure.colorbar(points, ax=track, label=f"error ({unit}, clipped at 1)")
    enu = (first.get("horizontal_plane") or {}).get("source", ENU.source) == ENU.source
    track.set(aspect="equal", xlabel="east (m)" if enu else f"horizontal axis 1 ({unit})",
              ylabel="north (m)" if enu else f"horizontal axis 2 ({unit})",
              title=f"error along the trajectory: {Path(first_name).name}")
    track.legend(loc="best", fontsize=8)
    width = 0.8 / len(results)
    for k, (name, metrics) in enumerate(results.items()):
        values = [metrics["availability"][f"{t:g}{suffix}"] or 0.0 for t in THRESHOLDS_M]
        bars.bar(np.arange(len(THRESHOLDS_M)) + k * width, values, width,
                 label=Path(name).name)
    bars.set_xticks(np.arange(len(THRESHOLDS_M)) + width * (len(results) - 1) / 2,
                    [f"< {t:g} {unit}" for t in THRESHOLDS_M])
    bars.set(ylim=(0, 1), ylabel="availability", title="availability per results table")
    bars.legend(loc="lower right", fontsize=8)
    return save_png(figure, output, 130, overwrite)
