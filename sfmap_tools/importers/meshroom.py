"""Meshroom / AliceVision ``cameras.sfm`` (``sfmap build --format meshroom``).

A JSON file (every number a string) of ``views`` (``viewId``, ``poseId``, ``intrinsicId``,
``path``, size), ``intrinsics`` and ``poses``. Conventions, checked on the sample in
``../shared/data/formats/meshroom_sfm``: ``pose.transform.rotation`` is 9 values, row-major,
camera-to-world (its columns are the camera axes in the world), ``center`` the camera centre;
camera axes as OpenCV's; the world's scale and axes are arbitrary (scale unknown). Intrinsics:
``pxFocalLength`` (or ``focalLength`` in mm times width / ``sensorWidth``), ``principalPoint``
in pixels with the image centre at ``(w / 2, h / 2)`` (moved by -0.5 px to sfmap's integer
pixel centres), absolute in files of version 1.0 and 1.1, an offset from the centre from
1.2 on; ``pinhole`` -> PINHOLE, ``radial1`` -> SIMPLE_RADIAL, ``radial3`` -> FULL_OPENCV
(k1, k2, k3), ``brown`` -> FULL_OPENCV (k1, k2, k3, t1, t2), ``fisheye4`` -> OPENCV_FISHEYE;
other types are refused per intrinsic, their views counted. Views without a pose (not
reconstructed) are dropped with that reason. Image paths are the capture machine's (often
absolute Windows paths): images are found by file name in the source, its ``images/`` folder
or ``--images``. No capture times: frames are timed by name order at 10 Hz.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PureWindowsPath
from typing import Any

import numpy as np

from sfmap_format import Camera, Session
from sfmap_format.pose import is_rotation_matrix

from ..common.textio import images_under, safe_id
from .base import ImportedDataset, ImportedFrame, SourceError
from .jsonfields import json_mentions, read_json, source_camera

__all__ = ["Options", "detect", "load"]


@dataclass(frozen=True)
class Options:
    """What the Meshroom importer takes besides the folder."""

    #: the folder of the images (default: found by name under the source)
    images: Path | None = None
    #: the session's id (default: the folder name)
    session_id: str | None = None


def _sfm_file(source: Path) -> Path | None:
    """The source's AliceVision SfM file (a JSON object with ``views``)."""
    for name in ("cameras.sfm", "sfm.json", "cameras.json"):
        if json_mentions(source / name, "views"):
            return source / name
    return None


def detect(source: Path) -> bool:
    return _sfm_file(source) is not None


def _float(value: Any, where: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise SourceError(f"{where}: {value!r} is not a number") from None
    if not np.isfinite(number):
        raise SourceError(f"{where}: {value!r} is not a number")
    return number


def sfmap_camera(values: dict[str, Any], version: tuple[int, ...], camera_id: str) -> Camera:
    """The sfmap camera of an AliceVision intrinsic (see the module docstring)."""
    where = f"intrinsic {values.get('intrinsicId')}"
    width, height = int(_float(values.get("width"), where)), int(_float(values.get("height"),
                                                                         where))
    if "pxFocalLength" in values and _float(values["pxFocalLength"], where) > 0:
        focal = values["pxFocalLength"]
        fx = fy = _float(focal[0] if isinstance(focal, list) else focal, where)
        if isinstance(focal, list) and len(focal) > 1:
            fy = _float(focal[1], where)
    else:
        fx = fy = _float(values.get("focalLength"), where) * width / _float(
            values.get("sensorWidth"), where)
    point = values.get("principalPoint") or [width / 2, height / 2]
    cx, cy = _float(point[0], where), _float(point[1], where)
    if version >= (1, 2, 0):
        cx, cy = cx + width / 2, cy + height / 2
    cx, cy = cx - 0.5, cy - 0.5
    k = [_float(v, where) for v in values.get("distortionParams") or []]
    kind = values.get("type", "pinhole")
    padded = k + [0.0] * 5
    params: tuple[float, ...]
    if kind == "pinhole":
        model, params = "PINHOLE", (fx, fy, cx, cy)
    elif kind == "radial1":
        model, params = "SIMPLE_RADIAL", ((fx + fy) / 2, cx, cy, padded[0])
    elif kind in ("radial3", "brown"):
        k1, k2, k3 = padded[:3]
        p1, p2 = (padded[3], padded[4]) if kind == "brown" else (0.0, 0.0)
        model, params = "FULL_OPENCV", (fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0)
    elif kind == "fisheye4":
        model, params = "OPENCV_FISHEYE", (fx, fy, cx, cy, *padded[:4])
    else:
        raise SourceError(f"{where}: camera type {kind} is not one sfmap stores")
    return source_camera(where, camera_id, model, width, height, params)


def _pose(values: dict[str, Any], where: str) -> np.ndarray:
    transform = (values.get("pose") or {}).get("transform") or {}
    try:
        rotation = np.array([float(v) for v in transform["rotation"]]).reshape(3, 3)
        centre = np.array([float(v) for v in transform["center"]]).reshape(3)
    except (KeyError, TypeError, ValueError):
        raise SourceError(f"{where}: no rotation (9 numbers) and center (3)") from None
    if not np.isfinite(rotation).all() or not np.isfinite(centre).all() or \
            not is_rotation_matrix(rotation, 1e-3):
        raise SourceError(f"{where}: the rotation is not a rotation matrix")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation, centre  # camera-to-world
    return T


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    path = _sfm_file(source)
    if path is None:
        raise SourceError(f"{source}: no cameras.sfm (an AliceVision SfM JSON with views)")
    data = read_json(path)
    if not isinstance(data, dict):
        raise SourceError(f"{path}: not an AliceVision SfM file")
    try:
        version = tuple(int(v) for v in data.get("version", ["1", "0", "0"]))
    except (TypeError, ValueError):
        raise SourceError(f"{path}: version is not numbers") from None
    cameras: dict[str, Camera] = {}
    refused: dict[str, str] = {}
    for values in data.get("intrinsics") or []:
        key = str(values.get("intrinsicId"))
        try:
            cameras[key] = sfmap_camera(values, version, f"cam{len(cameras)}")
        except SourceError as exc:
            refused[key] = str(exc)
    poses = {str(p.get("poseId")): p for p in data.get("poses") or [] if isinstance(p, dict)}
    roots = [r for r in (options.images, source / "images", source)
             if r is not None and r.is_dir()]
    found = images_under(roots)
    drops: list[tuple[str, str]] = []
    views = []
    for view in data.get("views") or []:
        name = PureWindowsPath(str(view.get("path", ""))).name or str(view.get("viewId"))
        intrinsic, pose = str(view.get("intrinsicId")), str(view.get("poseId"))
        if intrinsic in refused:
            drops.append((name, refused[intrinsic]))
        elif intrinsic not in cameras:
            drops.append((name, f"intrinsic {intrinsic} is not in {path.name}"))
        elif pose not in poses:
            drops.append((name, "not reconstructed (no pose)"))
        else:
            image = found.get(name)
            if image is None:
                drops.append((name, "image not found (by file name, under the source)"))
                continue
            try:
                views.append((name, image, _pose(poses[pose], f"pose {pose}"), intrinsic))
            except SourceError as exc:
                drops.append((name, str(exc)))
    if not views:
        raise SourceError(f"{path}: no posed view with an image ({len(drops)} dropped, e.g. "
                          f"{drops[0][1] if drops else 'none'})")
    views.sort(key=lambda v: v[0])
    used = sorted({cameras[v[3]].camera_id for v in views})
    session = Session(session_id=safe_id(options.session_id or source.name), name=source.name,
                      sensor="Meshroom / AliceVision SfM", source=str(source),
                      time_system="unknown")

    def frames() -> Iterator[ImportedFrame]:
        for k, (name, image, T, intrinsic) in enumerate(views):
            yield ImportedFrame(name=safe_id(Path(name).stem), timestamp_ns=k * 100_000_000,
                                T_world_cam=T, image_path=image,
                                camera_id=cameras[intrinsic].camera_id)

    return ImportedDataset(format="meshroom", cameras=[c for c in cameras.values()
                                                       if c.camera_id in used],
                           session=session, frames=frames(), frame_count=len(views),
                           drops=drops, metric_scale=False,
                           warnings=[f"{path.name} has no capture times: frames are timed "
                                     + "by name order at 10 Hz"],
                           parameters={"file": path.name,
                                       "version": ".".join(map(str, version))})
