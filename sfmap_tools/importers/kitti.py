"""KITTI odometry: ``calib.txt`` (P0/P1), ``image_0``/``image_1`` or ``image_l``/``image_r``,
poses as 3x4 camera-to-world rows (``poses.txt``, ``poses/XX.txt`` or ``--poses``; a leading
time column is accepted), ``times.txt`` in seconds (else frame index at 10 Hz, with a warning).

Convention: a KITTI pose row is ``T_world_cam0`` (camera-to-world), so it is used as is; world is
the first camera frame, not geo-referenced. With the right camera, depth comes from stereo.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sfmap_format import Camera, Session

from ..common.imageio import read_image
from ..common.textio import image_files, read_numeric, read_table, require_file, safe_id
from ..common.timeconv import seconds_to_ns
from ..depth.grids import backproject_depth
from .base import ImportedDataset, ImportedFrame, SourceError
from .stereo import stereo_depth

__all__ = ["detect", "kitti_pose_rows", "load", "parse_calib"]

_LEFT, _RIGHT = ("image_0", "image_l"), ("image_1", "image_r")


def detect(source: Path) -> bool:
    return (source / "calib.txt").is_file() and any((source / d).is_dir() for d in _LEFT)


def parse_calib(path: Path) -> dict[str, np.ndarray]:
    """``{name: 3x4 matrix}`` from KITTI ``calib.txt`` lines ``P0: v1 ... v12`` (lines without
    a label are taken as P0, P1, ... in order)."""
    out: dict[str, np.ndarray] = {}
    for number, fields in read_table(require_file(path, "KITTI calib.txt")):
        labelled = not _is_number(fields[0])
        name = fields[0].rstrip(":") if labelled else f"P{len(out)}"  # unlabelled: P0, P1, ...
        try:
            values = [float(v) for v in fields[int(labelled):]]
        except ValueError:
            raise SourceError(f"{path}:{number}: not a number in line {name}") from None
        if len(values) == 12:
            out[name] = np.asarray(values).reshape(3, 4)
    if "P0" not in out:
        raise SourceError(f"{path}: no P0 line")
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def kitti_pose_rows(path: Path) -> np.ndarray:
    """(N, 4, 4) camera-to-world matrices from 12- or 13-column (time first) KITTI rows."""
    table = read_numeric(path, (12, 13))
    rows = table[:, -12:].reshape(-1, 3, 4)
    matrices = np.tile(np.eye(4), (len(rows), 1, 1))
    matrices[:, :3, :] = rows
    return matrices


def _find_poses(source: Path, poses: Path | None) -> Path:
    if poses is not None:
        return require_file(poses, "poses file")
    candidates = [source / "poses.txt", *sorted((source / "poses").glob("*.txt"))]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise SourceError(f"{source}: no poses.txt or poses/XX.txt; pass --poses FILE")


@dataclass(frozen=True)
class Options:
    """What the kitti importer takes besides the folder (``sfmap build --format kitti``)."""

    #: the poses file (12 or 13 columns; default: beside the sequence)
    poses: Path | None = None
    #: auto (stereo when a right camera exists), stereo, or none
    depth: str = "auto"
    #: the session's id (default: the folder name)
    session_id: str | None = None


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    poses, depth, session_id = options.poses, options.depth, options.session_id
    calib = parse_calib(source / "calib.txt")
    left_dir = next(source / d for d in _LEFT if (source / d).is_dir())
    right_dir = next((source / d for d in _RIGHT if (source / d).is_dir()), None)
    images = [p for p in image_files(left_dir) if p.suffix == ".png"]
    if not images:
        raise SourceError(f"{left_dir}: no PNG images")
    first, reason = read_image(images[0])
    if first is None:
        raise SourceError(f"{images[0]}: {reason}")
    p0 = calib["P0"]
    height, width = first.shape[:2]
    camera = Camera.pinhole("cam0", width, height, p0[0, 0], p0[1, 1], p0[0, 2], p0[1, 2])
    pose_path = _find_poses(source, poses)
    matrices = kitti_pose_rows(pose_path)
    warnings = []
    times_path = source / "times.txt"
    if times_path.is_file():
        times = read_numeric(times_path, (1, 13))[:, 0]
    else:
        times = np.arange(len(matrices)) * 0.1
        warnings.append(f"{source}: no times.txt; timestamps are frame index x 0.1 s (10 Hz)")
    use_stereo = depth in ("auto", "stereo") and right_dir is not None and "P1" in calib
    if depth == "stereo" and not use_stereo:
        raise SourceError(f"{source}: --depth stereo needs a right camera folder "
                           f"({' or '.join(_RIGHT)}) and a P1 line in calib.txt")
    baseline = -calib["P1"][0, 3] / calib["P1"][0, 0] if use_stereo else 0.0
    if use_stereo and not (camera.focal[0] > 0 and 0 < baseline < 100):
        raise SourceError(f"{source / 'calib.txt'}: P0/P1 give focal {camera.focal[0]:g} px and "
                          f"baseline {baseline:g} m; stereo needs both positive (and a baseline "
                          "under 100 m); pass --depth none to build without depth")
    session = Session(session_id=session_id or safe_id(source.name), name=source.name,
                      sensor=f"KITTI cam0 {width}x{height}"
                      + (" + cam1 stereo" if use_stereo else ""),
                      source=str(source), time_system="unknown")
    drops: list[tuple[str, str]] = []
    selected = []
    for image in images:
        try:
            index = int(image.stem)
        except ValueError:
            drops.append((image.name, "image name is not a frame number"))
            continue
        if index >= len(matrices):
            drops.append((image.name, "no pose for this frame"))
            continue
        if index >= len(times):
            drops.append((image.name, "no timestamp for this frame"))
            continue
        selected.append((image, index))

    def frames() -> Iterator[ImportedFrame]:
        for image, index in selected:
            depth_points = None
            if use_stereo and right_dir is not None:
                depth_points = _stereo_loader(image, right_dir / image.name, camera, baseline)
            yield ImportedFrame(name=f"{session.session_id}-{image.stem}",
                                timestamp_ns=seconds_to_ns(times[index], "frame time"),
                                T_world_cam=matrices[index], image_path=image,
                                depth_points=depth_points)

    return ImportedDataset(format="kitti", metric_scale=True,
                           cameras=[camera], session=session, frames=frames(),
                           frame_count=len(selected), drops=drops, warnings=warnings,
                           parameters={"poses": str(pose_path), "stereo": use_stereo,
                                       "baseline_m": baseline})


def _stereo_loader(left_path: Path, right_path: Path, camera: Camera, baseline: float):
    def load_points() -> np.ndarray | None:
        left = read_image(left_path, cv2.IMREAD_GRAYSCALE)[0]
        right = read_image(right_path, cv2.IMREAD_GRAYSCALE)[0]
        if left is None or right is None:
            return None
        return backproject_depth(stereo_depth(left, right, camera.focal[0], baseline), camera)
    return load_points
