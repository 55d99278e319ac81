"""TUM RGB-D: ``rgb/``, ``depth/`` and either ``associate.txt`` (as TUM's ``associate.py`` writes
it: ``t_rgb rgb/f t_depth depth/f [t_gt tx ty tz qx qy qz qw]``) or ``rgb.txt`` + ``depth.txt`` +
``groundtruth.txt`` associated by nearest timestamp within a tolerance.

Convention: TUM ground truth is ``T_world_cam`` with ``tx ty tz qx qy qz qw`` (scalar last), so
only the quaternion order changes. Depth PNGs are 16-bit, metres = value / 5000, registered to
the RGB camera. Timestamps are Unix seconds (UTC). TUM publishes intrinsics on its web page, not
in the data: pass a camera file, or the importer uses the published values of the sensor named in
the folder (fr1, fr2, fr3), with a warning.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sfmap_format import Camera, Session
from sfmap_format.pose import quat_wxyz_to_matrix, quat_xyzw_to_wxyz

from ..common.textio import (
    leaves_folder,
    read_numeric,
    read_table,
    read_timed_list,
    require_file,
    safe_id,
)
from ..common.timeconv import seconds_to_ns
from ..depth.grids import backproject_depth_image, read_depth_image
from .base import ImportedDataset, ImportedFrame, SourceError
from .calibration import read_camera_file

__all__ = ["TUM_CAMERAS", "associate", "detect", "load"]

#: Published intrinsics of the TUM RGB-D sensors (fx, fy, cx, cy, d0..d4 as k1 k2 p1 p2 k3).
TUM_CAMERAS = {
    "fr1": (517.3, 516.5, 318.6, 255.3, 0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
    "fr2": (520.9, 521.0, 325.1, 249.7, 0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
    "fr3": (535.4, 539.2, 320.1, 247.6, 0.0, 0.0, 0.0, 0.0, 0.0),
}
DEPTH_FACTOR = 5000.0


def detect(source: Path) -> bool:
    return (source / "rgb").is_dir() and (
        (source / "associate.txt").is_file() or (source / "rgb.txt").is_file())


def _camera(source: Path, camera_file: Path | None, warnings: list[str]) -> Camera:
    if camera_file is not None:
        return read_camera_file(camera_file, "rgb")
    name = source.name.lower().replace("freiburg", "fr")
    sensor = next((k for k in TUM_CAMERAS if k in name), None)
    if sensor is None:
        raise SourceError(f"{source}: cannot tell the TUM sensor (fr1/fr2/fr3) from the folder "
                           "name; pass --camera FILE (JSON: model, width, height, params)")
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = TUM_CAMERAS[sensor]
    warnings.append(f"{source}: using TUM's published {sensor} intrinsics")
    return Camera(camera_id="rgb", model="FULL_OPENCV", width=640, height=480,
                  params=(fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0))


def associate(times_a: np.ndarray, times_b: np.ndarray, tolerance: float) -> np.ndarray:
    """Index into ``times_b`` nearest to each of ``times_a``, or -1 beyond ``tolerance`` s
    (all -1 when ``times_b`` is empty)."""
    if len(times_b) == 0:
        return np.full(len(times_a), -1, np.intp)
    order = np.argsort(times_b)
    sorted_b = times_b[order]
    pos = np.clip(np.searchsorted(sorted_b, times_a), 1, max(len(sorted_b) - 1, 1))
    left, right = sorted_b[pos - 1], sorted_b[np.minimum(pos, len(sorted_b) - 1)]
    nearest = np.where(np.abs(times_a - left) <= np.abs(times_a - right), pos - 1,
                       np.minimum(pos, len(sorted_b) - 1))
    ok = np.abs(sorted_b[nearest] - times_a) <= tolerance
    return np.where(ok, order[nearest], -1)


def _rows(source: Path, tolerance: float, drops: list[tuple[str, str]]
          ) -> list[tuple[float, str, str | None, np.ndarray]]:
    """(t_rgb, rgb file, depth file or None, pose 7-vector) per associated frame."""
    assoc = source / "associate.txt"
    if assoc.is_file():
        table = read_table(assoc)
        if all(len(f) == 12 for _, f in table):
            out = []
            for number, f in table:
                try:
                    out.append((float(f[0]), f[1], f[3], np.array([float(v) for v in f[5:12]])))
                except ValueError:
                    raise SourceError(f"{assoc}:{number}: unparseable line") from None
            return out
        if not all(len(f) == 4 for _, f in table):
            raise SourceError(f"{assoc}: expected 4 (rgb, depth) or 12 (rgb, depth, pose) "
                               "columns per line")
        pairs = [(_seconds(assoc, n, f[0]), f[1], f[3]) for n, f in table]
    else:
        rgb = read_timed_list(source / "rgb.txt")
        depth = read_timed_list(source / "depth.txt") if (source / "depth.txt").is_file() else []
        matched = associate(np.array([t for t, _ in rgb]), np.array([t for t, _ in depth]),
                            tolerance) if depth else np.full(len(rgb), -1)
        pairs = [(t, name, depth[j][1] if j >= 0 else None) for (t, name), j in zip(rgb, matched)]
    gt = read_numeric(require_file(source / "groundtruth.txt", "TUM groundtruth.txt"), 8)
    index = associate(np.array([p[0] for p in pairs]), gt[:, 0], tolerance)
    out = []
    for (t, rgb_name, depth_name), j in zip(pairs, index):
        if j < 0:
            drops.append((rgb_name, f"no pose within {tolerance} s"))
            continue
        out.append((t, rgb_name, depth_name, gt[j, 1:]))
    return out


def _seconds(path: Path, line: int, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise SourceError(f"{path}:{line}: timestamp {text!r} is not a number") from None


@dataclass(frozen=True)
class Options:
    """What the tum importer takes besides the folder (``sfmap build --format tum``)."""

    #: the camera (JSON or OpenCV YAML; default: the fr1/fr2/fr3 calibration the folder name says)
    camera_file: Path | None = None
    #: image-to-pose association tolerance, seconds
    tolerance: float = 0.02
    #: depth PNG counts per metre
    depth_factor: float = DEPTH_FACTOR
    #: the session's id (default: the folder name)
    session_id: str | None = None


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    camera_file, tolerance = options.camera_file, options.tolerance
    depth_factor, session_id = options.depth_factor, options.session_id
    warnings: list[str] = []
    drops: list[tuple[str, str]] = []
    camera = _camera(source, camera_file, warnings)
    rows = []
    for row in _rows(source, tolerance, drops):
        if leaves_folder(row[1]) or (row[2] is not None and leaves_folder(row[2])):
            drops.append((row[1], "its image or depth path points outside the source folder"))
        else:
            rows.append(row)
    session = Session(session_id=session_id or safe_id(source.name), name=source.name,
                      sensor="TUM RGB-D Kinect", source=str(source), time_system="UTC")

    def frames() -> Iterator[ImportedFrame]:
        for t, rgb_name, depth_name, pose in rows:
            T = np.eye(4)
            T[:3, :3] = quat_wxyz_to_matrix(_unit(quat_xyzw_to_wxyz(pose[3:7])))
            T[:3, 3] = pose[:3]
            depth_loader = None if depth_name is None else _depth_loader(
                source / depth_name, camera, depth_factor)
            yield ImportedFrame(name=safe_id(Path(rgb_name).stem),
                                timestamp_ns=seconds_to_ns(t, "frame time"), T_world_cam=T,
                                image_path=source / rgb_name,
                                depth_points=depth_loader)

    return ImportedDataset(format="tum", metric_scale=True,
                           cameras=[camera], session=session, frames=frames(),
                           frame_count=len(rows), time_system="UTC", drops=drops,
                           warnings=warnings, parameters={"tolerance_s": tolerance,
                                                          "depth_factor": depth_factor})


def _unit(q: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(q)
    if not 0.99 < norm < 1.01:
        raise SourceError(f"quaternion {q.tolist()} is far from unit norm ({norm:.4f})")
    return q / norm


def _depth_loader(path: Path, camera: Camera, factor: float):
    def load_points() -> np.ndarray:
        return backproject_depth_image(read_depth_image(path, "png16", 1.0 / factor), camera)
    return load_points
