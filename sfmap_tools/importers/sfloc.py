"""SF-Loc / DBA-Fusion output: ``sf_map.pkl``, or ``poses_post.txt`` + ``depth_video.pkl``.

``sf_map.pkl`` (the reference pipeline's map) is a dict: ``image`` (JPEG bytes per frame),
``disps`` (16-bit PNG bytes per frame: depth in centimetres on the 1/8 grid), ``poses`` (N x 7,
or flat 7N, ``tx ty tz qx qy qz qw`` of IMU-to-world in ENU), ``tstamps`` (seconds),
``descriptor`` (N x D), and optionally ``xyz_ref`` (ECEF origin of the ENU frame), ``calib``
(``fx fy cx cy k1 k2 p1 p2``) and ``vpr_model`` (the descriptor model's name, backbone, size).
The alternative pair: ``poses_post.txt`` (rows ``t tx ty tz qx qy qz qw``, IMU-to-world) and
``depth_video.pkl`` (``disps``: keyframe index -> inverse depth in 1/m on the 1/8 grid;
``stamps``: index -> seconds; optionally ``Tic``), with the images in ``--images DIR``.

Conventions: the camera-IMU extrinsic ``i_T_c`` (camera-to-IMU, OpenCV YAML as SF-Loc's calib
files write it) gives ``T_world_cam = T_world_imu @ i_T_c``. The depth grid is DROID's: the
image intrinsics divided by 8, kept exactly as the grid's own camera. JPEG bytes are kept as
they are. Pickles are read with :mod:`.safe_pickle` (no code from the file runs, torch is not
needed).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sfmap_format import Camera, Datum, DescriptorSetInfo, FormatError, ModelCard, Session
from sfmap_format.geodesy import ecef2geodetic
from sfmap_format.pose import pose_matrix, quat_xyzw_to_wxyz

from ..timeconv import seconds_to_ns
from .base import ImportedDataset, ImportedFrame, SourceError
from .calibration import read_opencv_matrix
from .depth import backproject_depth
from .safe_pickle import load_pickle
from .textio import read_numeric, safe_id, timed_images
from .tum import associate

__all__ = ["detect", "load"]

MAP_FILE = "sf_map.pkl"
GRID_SCALE = 8


def detect(source: Path) -> bool:
    return (source / MAP_FILE).is_file() or (
        (source / "poses_post.txt").is_file() and (source / "depth_video.pkl").is_file())


def _extrinsic(source: Path, extrinsic: Path | None, fallback: Any) -> np.ndarray:
    """``i_T_c`` from the given YAML, a single ``*.yaml`` in SRC, or the pickle's ``Tic``."""
    if extrinsic is None:
        candidates = sorted(source.glob("*.yaml"))
        if len(candidates) == 1:
            extrinsic = candidates[0]
    if extrinsic is not None:
        T = read_opencv_matrix(extrinsic, "i_T_c", (4, 4))
    elif fallback is not None:
        T = np.asarray(fallback, dtype=np.float64).reshape(4, 4)
    else:
        raise SourceError(f"{source}: no camera-IMU extrinsic; pass --extrinsic CALIB.yaml "
                          "(OpenCV YAML with i_T_c, camera-to-IMU)")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise SourceError(f"{extrinsic or source}: i_T_c is not a rigid transform")
    u, _, vt = np.linalg.svd(R)
    T = T.copy()
    T[:3, :3] = u @ vt
    return T


def _calib(source: Path, calib: Path | None, stored: Any) -> np.ndarray:
    if calib is not None:
        values = read_numeric(calib, (4, 8))[0]
    elif stored is not None and np.size(stored) in (4, 8):
        values = np.asarray(stored, dtype=np.float64).ravel()
    else:
        raise SourceError(f"{source}: no intrinsics in the map; pass --calib FILE (SF-Loc "
                          "calib txt: fx fy cx cy [k1 k2 p1 p2])")
    return np.pad(values, (0, 8 - len(values)))


def _cameras(calib: np.ndarray, width: int, height: int) -> tuple[Camera, Camera]:
    """The image camera and DROID's 1/8 grid camera (intrinsics / 8)."""
    fx, fy, cx, cy = calib[:4]
    try:
        if np.any(calib[4:8]):
            camera = Camera(camera_id="cam0", model="OPENCV", width=width, height=height,
                            params=tuple(float(v) for v in calib[:8]))
        else:
            camera = Camera.pinhole("cam0", width, height, fx, fy, cx, cy)
        grid = Camera.pinhole("cam0-depth", width // GRID_SCALE, height // GRID_SCALE,
                              fx / GRID_SCALE, fy / GRID_SCALE, cx / GRID_SCALE,
                              cy / GRID_SCALE)
    except FormatError as exc:
        raise SourceError(f"SF-Loc intrinsics: {exc}") from None
    return camera, grid


def _poses(rows: np.ndarray, i_T_c: np.ndarray, origin: str) -> np.ndarray:
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim == 1 and rows.size % 7 == 0:
        rows = rows.reshape(-1, 7)  # SF-Loc concatenates the 7-vectors
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise SourceError(f"{origin}: poses must be N x 7 (tx ty tz qx qy qz qw)")
    q = quat_xyzw_to_wxyz(rows[:, 3:7])
    norms = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(np.abs(norms - 1) > 0.01):
        bad = int(np.argmax(np.abs(norms - 1) > 0.01))
        raise SourceError(f"{origin}: pose {bad} has a quaternion of norm {norms[bad, 0]:.4f}")
    return pose_matrix(rows[:, :3], q / norms) @ i_T_c


def _datum(xyz_ref: Any) -> Datum | None:
    if xyz_ref is None or np.size(xyz_ref) != 3:
        return None
    lat, lon, h = ecef2geodetic(np.asarray(xyz_ref, dtype=np.float64).ravel())
    return Datum(origin_lat_deg=float(lat), origin_lon_deg=float(lon), origin_height_m=float(h))


def _descriptor_set(data: dict, count: int, origin: str
                    ) -> tuple[DescriptorSetInfo | None, np.ndarray | None]:
    matrix = data.get("descriptor")
    if matrix is None or np.size(matrix) == 0:
        return None, None
    matrix = np.asarray(matrix, dtype=np.float32).reshape(count, -1)
    norms = np.linalg.norm(matrix, axis=1, keepdims=True)
    if np.any(norms == 0) or not np.all(np.isfinite(matrix)):
        raise SourceError(f"{origin}: descriptor rows must be finite and non-zero")
    model = data.get("vpr_model") or {}
    name = str(model.get("method", "sfloc-vpr"))
    card = ModelCard(name=name, version=str(model.get("backbone", "unknown")),
                     dim=matrix.shape[1], preprocessing={
                         k: v for k, v in model.items() if k not in ("method", "backbone")},
                     description="imported from an SF-Loc sf_map.pkl; weights digest unknown")
    return DescriptorSetInfo(name=safe_id(name), card=card), matrix / norms


def _load_map(source: Path, extrinsic: Path | None, calib: Path | None) -> ImportedDataset:
    path = source / MAP_FILE
    data = load_pickle(path)
    if not isinstance(data, dict):
        raise SourceError(f"{path}: expected a dict")
    missing = [k for k in ("image", "disps", "poses", "tstamps") if k not in data]
    if missing:
        raise SourceError(f"{path}: missing keys {', '.join(missing)}")
    images, disps, tstamps = list(data["image"]), list(data["disps"]), list(data["tstamps"])
    T = _poses(data["poses"], _extrinsic(source, extrinsic, None), str(path))
    if not (len(images) == len(disps) == len(tstamps) == len(T)):
        raise SourceError(f"{path}: {len(images)} images, {len(disps)} depth maps, "
                          f"{len(tstamps)} times and {len(T)} poses; they must agree")
    first = cv2.imdecode(np.frombuffer(bytes(images[0]), np.uint8), cv2.IMREAD_GRAYSCALE)
    if first is None:
        raise SourceError(f"{path}: image 0 is not a JPEG")
    camera, grid = _cameras(_calib(source, calib, data.get("calib")), first.shape[1],
                            first.shape[0])
    info, matrix = _descriptor_set(data, len(T), str(path))
    session = Session(session_id=safe_id(source.name), name=source.name,
                      sensor="SF-Loc map frames", source=str(path))

    def frames() -> Iterator[ImportedFrame]:
        for i in range(len(T)):
            yield ImportedFrame(
                name=f"{session.session_id}-{i:06d}",
                timestamp_ns=seconds_to_ns(float(np.asarray(tstamps[i])), "frame time"),
                T_world_cam=T[i], image_path=path, image_jpeg=bytes(images[i]),
                depth_points=_png_depth(bytes(disps[i]), grid),
                descriptors={info.name: matrix[i]} if info is not None else {})

    return ImportedDataset(format="sfloc", metric_scale=True,
                           cameras=[camera], session=session, frames=frames(),
                           frame_count=len(T), datum=_datum(data.get("xyz_ref")),
                           grid_cameras={camera.camera_id: grid},
                           descriptor_sets=[info] if info is not None else [],
                           parameters={"file": str(path), "extrinsic": "i_T_c"})


def _png_depth(png: bytes, grid: Camera):
    def load_points() -> np.ndarray | None:
        counts = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        if counts is None or counts.dtype != np.uint16 or counts.shape != (grid.height,
                                                                           grid.width):
            return None
        return backproject_depth(counts.astype(np.float64) * 0.01, grid)
    return load_points


def _inverse_depth(disp: np.ndarray, grid: Camera):
    def load_points() -> np.ndarray | None:
        d = np.asarray(disp, dtype=np.float64)
        if d.shape != (grid.height, grid.width):
            return None
        with np.errstate(divide="ignore"):
            depth = np.where(d > 0, 1.0 / d, 0.0)
        return backproject_depth(depth, grid)
    return load_points


def _image_list(folder: Path) -> tuple[np.ndarray, list[Path]]:
    """Image times and paths: ``images.txt`` (``timestamp path``) or stems read as seconds."""
    rows, _ = timed_images(folder, [folder / "images.txt"])
    if rows is None:
        raise SourceError(f"{folder}: image names must be timestamps in seconds, or list them "
                          f"in {folder / 'images.txt'}")
    if not rows:
        raise SourceError(f"{folder}: no images")
    return np.array([t for t, _ in rows]), [p for _, p in rows]


def _load_video(source: Path, extrinsic: Path | None, calib: Path | None,
                images: Path | None, tolerance: float) -> ImportedDataset:
    path = source / "depth_video.pkl"
    data = load_pickle(path)
    if not isinstance(data, dict) or "disps" not in data or "stamps" not in data:
        raise SourceError(f"{path}: expected a dict with 'disps' and 'stamps'")
    keys = sorted(data["stamps"])
    stamps = np.array([float(np.asarray(data["stamps"][k])) for k in keys])
    i_T_c = _extrinsic(source, extrinsic, data.get("Tic"))
    table = read_numeric(source / "poses_post.txt", 8)
    T_all = _poses(table[:, 1:8], i_T_c, str(source / "poses_post.txt"))
    if images is None:
        raise SourceError(f"{source}: poses_post.txt + depth_video.pkl need --images DIR "
                          "(the keyframe images)")
    image_times, image_paths = _image_list(images)
    first = cv2.imread(str(image_paths[0]), cv2.IMREAD_GRAYSCALE)
    if first is None:
        raise SourceError(f"{image_paths[0]}: unreadable image")
    camera, grid = _cameras(_calib(source, calib, data.get("calib")), first.shape[1],
                            first.shape[0])
    pose_index = associate(stamps, table[:, 0], tolerance)
    image_index = associate(stamps, image_times, tolerance)
    drops, selected = [], []
    for key, t, p, im in zip(keys, stamps, pose_index, image_index):
        name = f"keyframe {key}"
        if p < 0:
            drops.append((name, f"no pose within {tolerance} s"))
        elif im < 0:
            drops.append((name, f"no image within {tolerance} s"))
        else:
            selected.append((key, t, T_all[p], image_paths[im]))
    session = Session(session_id=safe_id(source.name), name=source.name,
                      sensor="DBA-Fusion keyframes", source=str(source))

    def frames() -> Iterator[ImportedFrame]:
        for key, t, T, image in selected:
            yield ImportedFrame(name=f"{session.session_id}-{int(key):06d}",
                                timestamp_ns=seconds_to_ns(t, "frame time"), T_world_cam=T,
                                image_path=image,
                                depth_points=_inverse_depth(data["disps"][key], grid))

    return ImportedDataset(format="sfloc", metric_scale=True,
                           cameras=[camera], session=session, frames=frames(),
                           frame_count=len(selected), drops=drops,
                           datum=_datum(data.get("xyz_ref")),
                           grid_cameras={camera.camera_id: grid},
                           parameters={"file": str(path), "tolerance_s": tolerance})


def load(source: Path, extrinsic: Path | None = None, calib: Path | None = None,
         images: Path | None = None, tolerance: float = 0.005) -> ImportedDataset:
    if (source / MAP_FILE).is_file():
        return _load_map(source, extrinsic, calib)
    return _load_video(source, extrinsic, calib, images, tolerance)
