"""Camera and extrinsic files: sfmap camera JSON and OpenCV FileStorage YAML.

JSON: ``{"model": "PINHOLE", "width": 640, "height": 480, "params": [fx, fy, cx, cy]}`` (COLMAP
model names, pixel centres at integers; ``camera_id`` optional). OpenCV YAML, as calibration
tools write it: ``camera_matrix`` (or ``K``), ``distortion_coefficients`` (or ``D``, k1 k2 p1
p2 [k3]), ``image_width`` and ``image_height``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera, FormatError

from ..common.textio import require_file
from .base import SourceError

__all__ = ["read_camera_file", "read_opencv_matrix"]


def read_camera_file(path: Path, camera_id: str = "cam0") -> Camera:
    """The camera described by ``path`` (``.json``, or ``.yaml``/``.yml`` OpenCV storage)."""
    require_file(path, "camera file")
    if path.suffix.lower() in (".yaml", ".yml"):
        return _camera_from_yaml(path, camera_id)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return Camera(camera_id=str(data.get("camera_id", camera_id)), model=data["model"],
                      width=int(data["width"]), height=int(data["height"]),
                      params=tuple(float(p) for p in data["params"]))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError, RecursionError,
            OverflowError,
            FormatError) as exc:
        raise SourceError(f"{path}: not a camera JSON with model, width, height and params "
                          f"({exc})") from None


def _storage_node(storage: cv2.FileStorage, names: tuple[str, ...]) -> cv2.FileNode | None:
    for name in names:
        node = storage.getNode(name)
        if not node.empty():
            return node
    return None


#: What OpenCV's YAML parser raises on damaged or binary files (SystemError included: its
#: Python binding reports some parser failures that way).
_YAML_ERRORS = (cv2.error, SystemError, ValueError, OverflowError, TypeError)


def _open_storage(path: Path) -> cv2.FileStorage:
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except _YAML_ERRORS as exc:
        raise SourceError(f"{path}: not an OpenCV YAML file ({str(exc)[:200]})") from None
    if not storage.isOpened():
        raise SourceError(f"{path}: not an OpenCV YAML file")
    return storage


def _camera_from_yaml(path: Path, camera_id: str) -> Camera:
    try:
        return _camera_from_storage(path, _open_storage(path), camera_id)
    except SourceError:
        raise
    except _YAML_ERRORS as exc:
        raise SourceError(f"{path}: unreadable camera values ({str(exc)[:200]})") from None


def _camera_from_storage(path: Path, storage: cv2.FileStorage, camera_id: str) -> Camera:
    K_node = _storage_node(storage, ("camera_matrix", "K"))
    width = _storage_node(storage, ("image_width", "width"))
    height = _storage_node(storage, ("image_height", "height"))
    if K_node is None or width is None or height is None:
        raise SourceError(f"{path}: needs camera_matrix (or K), image_width and image_height")
    K = K_node.mat()
    D_node = _storage_node(storage, ("distortion_coefficients", "D"))
    D = np.zeros(0) if D_node is None or D_node.mat() is None else D_node.mat().ravel()
    if K is None or K.shape != (3, 3):
        raise SourceError(f"{path}: camera_matrix is not a 3x3 matrix")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    w, h = int(width.real()), int(height.real())
    try:
        if not np.any(D):
            return Camera.pinhole(camera_id, w, h, fx, fy, cx, cy)
        if len(D) <= 4:
            return Camera(camera_id=camera_id, model="OPENCV", width=w, height=h,
                          params=(fx, fy, cx, cy, *np.pad(D, (0, 4 - len(D))).tolist()))
        full = np.pad(D[:8], (0, 8 - min(len(D), 8)))
        return Camera(camera_id=camera_id, model="FULL_OPENCV", width=w, height=h,
                      params=(fx, fy, cx, cy, *full.tolist()))
    except FormatError as exc:
        raise SourceError(f"{path}: {exc}") from None


def read_opencv_matrix(path: Path, name: str, shape: tuple[int, int]) -> NDArray[np.float64]:
    """The matrix ``name`` of an OpenCV YAML file, checked to have ``shape``."""
    require_file(path, "OpenCV YAML file")
    storage = _open_storage(path)  # nodes are only valid while their storage lives
    try:
        node = _storage_node(storage, (name,))
        matrix = None if node is None else node.mat()
    except _YAML_ERRORS as exc:
        raise SourceError(f"{path}: unreadable {name} ({str(exc)[:200]})") from None
    finally:
        storage.release()
    if matrix is None:
        raise SourceError(f"{path}: no matrix named {name}")
    if matrix.shape != shape:
        raise SourceError(f"{path}: {name} is {matrix.shape[0]}x{matrix.shape[1]}, expected "
                          f"{shape[0]}x{shape[1]}")
    if not np.all(np.isfinite(matrix)):
        raise SourceError(f"{path}: {name} holds NaN or infinite values")
    return np.asarray(matrix, dtype=np.float64)
