"""nerfstudio and instant-ngp ``transforms.json`` (``sfmap build --format nerfstudio``).

Both tools write one JSON file: intrinsics at the top level and / or per frame (``fl_x fl_y
cx cy w h``, distortion ``k1 k2 k3 k4 p1 p2``; nerfstudio names the model in
``camera_model``, instant-ngp says ``is_fisheye``; ``camera_angle_x`` stands in for a missing
``fl_x``) and per frame ``file_path`` and ``transform_matrix``.

Conventions, checked against the samples in ``../shared/data/formats/nerfstudio_transforms``:
``transform_matrix`` is camera-to-world with OpenGL camera axes (x right, y up, looking along
-z), so the sfmap pose is ``T @ diag(1, -1, -1, 1)``; principal points are in COLMAP's
half-integer pixel convention (the tools copy them from COLMAP), moved by -0.5 px; the world
is the tool's (``applied_transform``, ``aabb_scale`` and colmap2nerf's re-centring included):
its scale is unknown, not metres. Paths may be Windows paths; an image missing where
``file_path`` says is looked for by name in the folders of the source (``ns-process-data``
keeps downscaled copies in ``images_2/`` ... ``images_8/``); images of another size than ``w x
h`` with the same aspect ratio scale the intrinsics (said in a warning). ``depth_file_path``
(16-bit PNG, ``depth_unit_scale_factor`` metres per count, default 1e-3) becomes the frame's
depth. ``ply_file_path`` (``ns-process-data``'s ``sparse_pc.ply``: COLMAP's points in the
same world as the poses) gives the frames without a depth file sparse depth, the points each
camera sees (:func:`sfmap_tools.depth.visibility.visible_points`: the cloud has no visibility
lists), as a COLMAP model's points would. The files carry no capture times: frames are timed
by name order at 10 Hz.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PureWindowsPath
from typing import Any

import cv2
import numpy as np

from sfmap_format import Camera, FormatError, Session
from sfmap_format.pose import is_rotation_matrix

from ..common.imageio import image_header
from ..common.ply import read_ply_vertices
from ..common.textio import leaves_folder, listed_file, safe_id
from ..depth.grids import backproject_depth_image
from ..depth.visibility import visible_points
from .base import DepthUnavailable, ImportedDataset, ImportedFrame, SourceError
from .jsonfields import json_mentions, json_number, read_json

__all__ = ["Options", "detect", "load"]

#: OpenGL camera axes to OpenCV's: y and z flipped.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
NOT_FOUND = "image not found (where file_path says, or by name in the source's folders)"
_INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2",
               "camera_model", "is_fisheye", "camera_angle_x", "camera_angle_y")


@dataclass(frozen=True)
class Options:
    """What the nerfstudio importer takes besides the folder."""

    #: the JSON file's name in the folder
    transforms: str = "transforms.json"
    #: the session's id (default: the folder name)
    session_id: str | None = None


def detect(source: Path) -> bool:
    return json_mentions(source / "transforms.json", "frames")


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    path = source / options.transforms
    data = _read(path)
    warnings: list[str] = []
    drops: list[tuple[str, str]] = []
    top = {k: data[k] for k in _INTRINSICS if k in data}
    cameras: dict[tuple[Any, ...], Camera] = {}
    frames: list[tuple[str, Path, np.ndarray, str, Path | None]] = []
    for k, frame in enumerate(data["frames"]):
        where = f"{path.name}: frames[{k}]"
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
            drops.append((f"frames[{k}]", "no file_path"))
            continue
        name = frame["file_path"]
        image = _image(source, name)
        if image is None:
            drops.append((name, NOT_FOUND))
            continue
        try:
            pose = _pose(frame.get("transform_matrix"), where)
            camera = _camera({**top, **{k: frame[k] for k in _INTRINSICS if k in frame}},
                             where, cameras, image, warnings)
        except SourceError as exc:
            drops.append((name, str(exc)))
            continue
        depth = frame.get("depth_file_path")
        depth_path = _image(source, depth) if isinstance(depth, str) else None
        frames.append((safe_id(PureWindowsPath(name).stem), image, pose, camera.camera_id,
                       depth_path))
    if not frames:
        raise SourceError(f"{path}: no frame with an image and a pose "
                          f"({len(drops)} dropped, e.g. {drops[0][1] if drops else 'none'})")
    frames.sort(key=lambda f: f[0])
    unit = float(data.get("depth_unit_scale_factor", 1e-3))
    session = Session(session_id=options.session_id or safe_id(source.name), name=source.name,
                      sensor="nerfstudio transforms.json", source=str(source),
                      time_system="unknown")
    by_id = {c.camera_id: c for c in cameras.values()}
    cloud = _point_cloud(source, data.get("ply_file_path"), path, warnings)

    def depth_points(pose: np.ndarray, camera: Camera, depth_path: Path | None) -> Any:
        if depth_path is not None:
            return _depth_loader(depth_path, camera, unit)
        if cloud is not None:
            return functools.partial(visible_points, cloud, pose, camera)
        return None

    def imported() -> Iterator[ImportedFrame]:
        for k, (name, image, pose, camera_id, depth_path) in enumerate(frames):
            yield ImportedFrame(name=name, timestamp_ns=k * 100_000_000, T_world_cam=pose,
                                image_path=image, camera_id=camera_id,
                                depth_points=depth_points(pose, by_id[camera_id], depth_path))

    warnings.append(f"{path.name} has no capture times: frames are timed by name order at "
                    "10 Hz")
    return ImportedDataset(format="nerfstudio", cameras=list(by_id.values()), session=session,
                           frames=imported(), frame_count=len(frames), drops=drops,
                           warnings=warnings, metric_scale=False,
                           sparse_depth=cloud is not None and all(f[4] is None for f in frames),
                           parameters={"transforms": options.transforms,
                                       "points": 0 if cloud is None else len(cloud),
                                       "applied_transform": data.get("applied_transform"),
                                       "aabb_scale": data.get("aabb_scale")})


def _read(path: Path) -> dict[str, Any]:
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise SourceError(f"{path}: no 'frames' list")
    return data


def _point_cloud(source: Path, name: Any, path: Path, warnings: list[str]
                 ) -> np.ndarray | None:
    """The world points of the PLY file ``ply_file_path`` names (None when it names none or
    the file is absent, which a warning says)."""
    if not isinstance(name, str):
        return None
    relative = name.replace("\\", "/")
    cloud = source / relative
    if leaves_folder(relative) or not listed_file(cloud):
        warnings.append(f"{path.name}: ply_file_path {name[:200]!r} is not a file in {source}: "
                        "no sparse depth from it")
        return None
    return read_ply_vertices(cloud)


def _image(source: Path, name: str) -> Path | None:
    """The file ``name`` stands for: as written (Windows separators too) inside ``source``,
    else a file of that name in one of the source's folders."""
    relative = name.replace("\\", "/")
    if leaves_folder(relative):
        return None
    direct = source / relative
    if listed_file(direct):
        return direct
    base = PureWindowsPath(name).name
    for folder in sorted(p for p in source.iterdir() if p.is_dir()):
        if listed_file(folder / base):
            return folder / base
    return None


def _pose(matrix: Any, where: str) -> np.ndarray:
    try:
        T = np.asarray(matrix, np.float64)
    except (TypeError, ValueError):
        raise SourceError(f"{where}: transform_matrix is not numbers") from None
    if T.shape == (3, 4):
        T = np.vstack([T, [0, 0, 0, 1]])
    if T.shape != (4, 4) or not np.isfinite(T).all() or \
            not is_rotation_matrix(T[:3, :3], 1e-3):
        raise SourceError(f"{where}: transform_matrix is not a 4 x 4 rigid transform")
    return T @ GL_TO_CV


def _camera(values: dict[str, Any], where: str, cameras: dict[tuple[Any, ...], Camera],
            image: Path, warnings: list[str]) -> Camera:
    """The frame's camera (one per distinct set of intrinsics and image size)."""
    width, height = int(json_number(values, "w", where)), int(json_number(values, "h", where))
    if "fl_x" not in values and "camera_angle_x" in values:
        values = {**values, "fl_x": width / 2 / math.tan(
            json_number(values, "camera_angle_x", where) / 2)}
    fx = json_number(values, "fl_x", where)
    fy = json_number(values, "fl_y", where, fx)
    cx = json_number(values, "cx", where, width / 2) - 0.5
    cy = json_number(values, "cy", where, height / 2) - 0.5
    k = [json_number(values, key, where, 0.0) for key in ("k1", "k2", "k3", "k4", "p1", "p2")]
    params: tuple[float, ...]
    model = str(values.get("camera_model") or
                ("OPENCV_FISHEYE" if values.get("is_fisheye") else "OPENCV"))
    if model == "OPENCV_FISHEYE":
        params = (fx, fy, cx, cy, k[0], k[1], k[2], k[3])
    elif model in ("OPENCV", "PINHOLE"):
        if model == "OPENCV" and (k[2] or k[3]):
            model, params = "FULL_OPENCV", (fx, fy, cx, cy, k[0], k[1], k[4], k[5], k[2], k[3],
                                            0.0, 0.0)
        elif model == "OPENCV":
            params = (fx, fy, cx, cy, k[0], k[1], k[4], k[5])
        else:
            params = (fx, fy, cx, cy)
    else:
        raise SourceError(f"{where}: camera_model {model} is not one sfmap stores "
                          "(OPENCV, OPENCV_FISHEYE, PINHOLE)")
    stored_width, stored_height, _ = image_header(image)
    key = (model, params, width, height, stored_width, stored_height)
    if key in cameras:
        return cameras[key]
    try:
        camera = Camera(camera_id=f"cam{len(cameras)}", model=model, width=width,
                        height=height, params=params)
        if stored_width and (stored_width, stored_height) != (width, height):
            if abs((stored_width / stored_height) / (width / height) - 1) > 0.01:
                raise SourceError(f"{where}: {image.name} is {stored_width}x{stored_height}, "
                                  f"the intrinsics are for {width}x{height} (another aspect "
                                  "ratio)")
            camera = camera.resized(stored_width, stored_height)
            warnings.append(f"{image.parent.name}/ images are {stored_width}x{stored_height}, "
                            f"the intrinsics for {width}x{height}: scaled to the images")
    except FormatError as exc:
        raise SourceError(f"{where}: {exc}") from None
    cameras[key] = camera
    return camera


def _depth_loader(path: Path, camera: Camera, unit_m: float) -> Any:
    def load_points() -> np.ndarray:
        counts = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if counts is None or counts.ndim != 2:
            raise DepthUnavailable("not a one-channel depth image", path.name)
        depth = counts.astype(np.float64) * unit_m
        depth[counts == 0] = np.nan
        return backproject_depth_image(depth, camera)

    return load_points
