"""SLAM keyframe trajectories with their images (``sfmap build --format orbslam``): ORB-SLAM2 /
ORB-SLAM3 output on a TUM-layout or EuRoC-layout sequence.

The source holds the trajectory ORB-SLAM saved in TUM rows (``KeyFrameTrajectory.txt``,
``CameraTrajectory.txt`` or ``*_TUM_Format.txt``: ``timestamp tx ty tz qx qy qz qw``,
camera-to-world ``Twc`` with OpenCV camera axes, the world being the first keyframe's camera)
and, in it or below it (or in ``--images``), the sequence it ran on: a TUM image list
``rgb.txt`` (``timestamp filename``, seconds) or EuRoC's ``mav0/cam0/data.csv``
(``timestamp [ns],filename``, images in ``mav0/cam0/data/``). Each pose is paired with the image
of the same time (within ``tolerance``); poses without an image are dropped, counted. The
camera comes from ``--camera`` (camera JSON or OpenCV YAML), else from the ORB-SLAM settings
file in the source (``Camera.fx`` or ``Camera1.fx`` ... ``Camera.width``; ``PinHole`` or
``KannalaBrandt8``) or EuRoC's ``sensor.yaml``; a camera made for another image size than the
images is refused (pass ``--camera``). Monocular runs have no scale: the map's unit is unknown
unless the settings describe a stereo or RGB-D run (``Camera.bf``, ``Stereo.b``,
``RGBD.DepthMapFactor``) or ``--scale metric`` says so. Times are the list's; epoch-like
times (after 2001) are taken as UTC, others as the sequence's own clock.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sfmap_format import Camera, FormatError, Session

from ..common.imageio import image_header
from ..common.poses import checked_pose
from ..common.textio import contained, listed_file, read_table, safe_id
from ..common.timeconv import seconds_to_ns
from .base import ImportedDataset, ImportedFrame, SourceError
from .calibration import read_camera_file
from .tum import associate

__all__ = ["TRAJECTORY_NAMES", "Options", "detect", "load"]

#: The trajectory files ORB-SLAM2 / ORB-SLAM3 save in TUM rows, preferred first.
TRAJECTORY_NAMES = ("KeyFrameTrajectory.txt", "KeyFrameTrajectory_TUM_Format.txt",
                    "CameraTrajectory.txt", "FrameTrajectory_TUM_Format.txt")
#: Times after this (2001-09-09 in seconds since 1970) are taken as UTC.
_EPOCH_LIKE_NS = 1_000_000_000 * 10**9
#: How deep below the source the image list and settings are looked for.
_SEARCH_DEPTH = 3


@dataclass(frozen=True)
class Options:
    """What the ORB-SLAM importer takes besides the folder."""

    #: the camera (JSON or OpenCV YAML); default: the settings file found in the source
    camera_file: Path | None = None
    #: the folder holding ``rgb.txt`` or ``mav0/`` (default: found under the source)
    images: Path | None = None
    #: pose-to-image time tolerance, seconds
    tolerance: float = 0.005
    #: the session's id (default: the folder name)
    session_id: str | None = None


def _trajectory(source: Path) -> Path | None:
    return next((source / name for name in TRAJECTORY_NAMES if (source / name).is_file()), None)


def detect(source: Path) -> bool:
    return _trajectory(source) is not None


def _below(root: Path, pattern: str) -> list[Path]:
    """Files matching ``pattern`` in ``root`` and up to :data:`_SEARCH_DEPTH` folders down."""
    found: list[Path] = []
    for depth in range(_SEARCH_DEPTH + 1):
        found += sorted(p for p in root.glob("/".join(["*"] * depth + [pattern])) if p.is_file())
    return found


def _image_list(source: Path, images: Path | None) -> tuple[Path, list[tuple[int, Path]]]:
    """The image list file and its (time ns, image path) rows."""
    root = images or source
    lists = _below(root, "rgb.txt") + [p for p in _below(root, "data.csv")
                                       if p.parent.name == "cam0" and p.parent.parent.name ==
                                       "mav0"]
    if not lists:
        raise SourceError(f"{root}: no image list (a TUM rgb.txt or EuRoC mav0/cam0/data.csv); "
                          "pass --images FOLDER")
    if len(lists) > 1:
        raise SourceError(f"{root}: several image lists ({', '.join(str(p) for p in lists[:4])})"
                          "; pass --images with the folder of the one ORB-SLAM ran on")
    path = lists[0]
    euroc = path.name == "data.csv"
    rows = []
    for number, fields in read_table(path, "," if euroc else None):
        if len(fields) != 2:
            raise SourceError(f"{path}:{number}: expected 'timestamp{',' if euroc else ''} "
                              "filename'")
        try:
            time_ns = int(fields[0]) if euroc else seconds_to_ns(fields[0], "timestamp")
        except ValueError as exc:
            raise SourceError(f"{path}:{number}: {exc}") from None
        folder = path.parent / "data" if euroc else path.parent
        rows.append((time_ns, contained(folder, fields[1], f"{path}:{number}: image")))
    if not rows:
        raise SourceError(f"{path}: no images listed")
    return path, rows


def _poses(path: Path) -> list[tuple[int, np.ndarray]]:
    """(time ns, T_world_cam) of the trajectory's rows; times in nanoseconds when the file
    wrote them so (EuRoC runs, as floats: only good for pairing with the images), else
    seconds."""
    out = []
    for number, fields in read_table(path):
        if len(fields) != 8:
            raise SourceError(f"{path}:{number}: expected 'timestamp tx ty tz qx qy qz qw'")
        try:
            stamp = float(fields[0])
            time_ns = (round(stamp) if stamp > 1e14 else
                       seconds_to_ns(fields[0], f"{path}:{number}: timestamp"))
            T = checked_pose(np.array(fields[1:4], float),
                             np.array([fields[7], *fields[4:7]], float))
        except ValueError as exc:
            raise SourceError(f"{path}:{number}: {exc}") from None
        out.append((time_ns, T))
    if not out:
        raise SourceError(f"{path}: no poses")
    return out


def _settings_value(storage: cv2.FileStorage, *names: str) -> float | None:
    """The first of ``names`` the settings file gives a number."""
    for name in names:
        node = storage.getNode(name)
        if not node.empty() and (node.isReal() or node.isInt()):
            return float(node.real())
    return None


def _settings_camera(path: Path) -> tuple[Camera, bool] | None:
    """The camera of an ORB-SLAM settings file, and whether the run was metric (stereo or
    RGB-D); None when ``path`` is not one."""
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):
        return None
    try:
        if not storage.isOpened():
            return None
        values = {key: _settings_value(storage, f"Camera1.{key}", f"Camera.{key}")
                  for key in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4")}
        width = _settings_value(storage, "Camera.width")
        height = _settings_value(storage, "Camera.height")
        if any(values[k] is None for k in ("fx", "fy", "cx", "cy")) or not width or not height:
            return None
        kind = storage.getNode("Camera.type").string() or "PinHole"
        metric = any(_settings_value(storage, name) is not None
                     for name in ("Camera.bf", "Stereo.b", "RGBD.DepthMapFactor",
                                  "DepthMapFactor"))
    finally:
        storage.release()
    k = {key: values[key] or 0.0 for key in ("k1", "k2", "p1", "p2", "k3", "k4")}
    intrinsics = (values["fx"], values["fy"], values["cx"], values["cy"])
    try:
        if kind == "KannalaBrandt8":
            camera = Camera(camera_id="cam0", model="OPENCV_FISHEYE", width=int(width),
                            height=int(height),
                            params=(*intrinsics, k["k1"], k["k2"], k["k3"], k["k4"]))
        else:
            camera = Camera(camera_id="cam0", model="FULL_OPENCV", width=int(width),
                            height=int(height), params=(*intrinsics, k["k1"], k["k2"], k["p1"],
                                                        k["p2"], k["k3"], 0.0, 0.0, 0.0))
    except FormatError as exc:
        raise SourceError(f"{path}: {exc}") from None
    return camera, metric


_LIST = r"^\s*{}\s*:\s*\[([^\]]*)\]"


def _euroc_camera(path: Path) -> Camera | None:
    """The camera of a EuRoC ``sensor.yaml`` (pinhole, radial-tangential), None if not one."""
    text = path.read_text(encoding="utf-8", errors="replace")

    def numbers(key: str) -> list[float] | None:
        match = re.search(_LIST.format(key), text, re.MULTILINE)
        try:
            return [float(v) for v in match.group(1).split(",")] if match else None
        except ValueError:
            return None

    intrinsics, size = numbers("intrinsics"), numbers("resolution")
    distortion = numbers("distortion_coefficients") or []
    if not intrinsics or len(intrinsics) != 4 or not size or len(size) != 2:
        return None
    k1, k2, p1, p2 = (distortion + [0.0] * 4)[:4]
    try:
        return Camera(camera_id="cam0", model="OPENCV", width=int(size[0]), height=int(size[1]),
                      params=(*intrinsics, k1, k2, p1, p2))
    except FormatError as exc:
        raise SourceError(f"{path}: {exc}") from None


def _camera(source: Path, options: Options, list_file: Path) -> tuple[Camera, bool | None, str]:
    """The camera, whether the run was metric (None: not said) and where the camera came from."""
    if options.camera_file is not None:
        return read_camera_file(options.camera_file, "cam0"), None, str(options.camera_file)
    for path in _below(source, "*.yaml"):
        found = _settings_camera(path)
        if found is not None:
            return found[0], found[1], str(path)
    sensor = list_file.parent / "sensor.yaml"
    if list_file.name == "data.csv" and sensor.is_file():
        camera = _euroc_camera(sensor)
        if camera is not None:
            return camera, None, str(sensor)
    raise SourceError(f"{source}: no camera (no ORB-SLAM settings YAML with Camera.fx or "
                      "Camera1.fx, no EuRoC sensor.yaml); pass --camera FILE")


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    trajectory = _trajectory(source)
    if trajectory is None:
        raise SourceError(f"{source}: no ORB-SLAM trajectory ({', '.join(TRAJECTORY_NAMES)})")
    list_file, images = _image_list(source, options.images)
    camera, metric, camera_source = _camera(source, options, list_file)
    poses = _poses(trajectory)
    nearest = associate(np.array([t for t, _ in poses]) / 1e9,
                        np.array([t for t, _ in images]) / 1e9, options.tolerance)
    drops: list[tuple[str, str]] = []
    frames = []
    for (time_ns, T), j in zip(poses, nearest.tolist()):
        name = f"{time_ns / 1e9:.6f}"
        if j < 0:
            drops.append((name, f"no image within {options.tolerance} s in {list_file.name}"))
        elif not listed_file(images[j][1]):
            drops.append((name, f"image missing (listed in {list_file.name})"))
        else:  # timed by the image list: exact, where float rows of ns lose the last digits
            frames.append((images[j][1], images[j][0], T))
    if not frames:
        raise SourceError(f"{trajectory}: no pose with an image ({len(drops)} dropped, e.g. "
                          f"{drops[0][1] if drops else 'none'})")
    width, height, _ = image_header(frames[0][0])
    if (width, height) != (camera.width, camera.height):
        raise SourceError(f"{camera_source}: the camera is for {camera.width}x{camera.height} "
                          f"images, {frames[0][0].name} is {width}x{height}; pass --camera FILE "
                          "with the calibration ORB-SLAM ran with")
    session = Session(session_id=options.session_id or safe_id(source.name), name=source.name,
                      sensor=f"ORB-SLAM ({trajectory.name})", source=str(source),
                      time_system="UTC" if frames[0][1] > _EPOCH_LIKE_NS else "unknown")

    def imported() -> Iterator[ImportedFrame]:
        for image, time_ns, T in frames:
            yield ImportedFrame(name=safe_id(image.stem), timestamp_ns=time_ns, T_world_cam=T,
                                image_path=image)

    return ImportedDataset(format="orbslam", cameras=[camera], session=session,
                           frames=imported(), frame_count=len(frames), drops=drops,
                           time_system=session.time_system, metric_scale=metric,
                           parameters={"trajectory": trajectory.name,
                                       "image_list": str(list_file.relative_to(
                                           options.images or source)),
                                       "camera": camera_source,
                                       "tolerance_s": options.tolerance})
