"""Read a COLMAP sparse model (``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``).

Only what an importer needs is kept: cameras, each registered image's world-to-camera pose,
camera and the 3-D point ids it observes, and the points' coordinates. The binary layout is
COLMAP's documented little-endian one; every count is checked against the bytes left, so a
truncated or hostile file gives a clear error instead of a huge allocation.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .base import SourceError

__all__ = ["COLMAP_MODELS", "ColmapCamera", "ColmapImage", "ColmapModel", "find_model",
           "read_model"]

#: COLMAP model id -> (name, number of parameters), as pycolmap 4.2 defines them. Models 11-17
#: are parsed (so the rest of a binary model reads) but sfmap does not store them.
COLMAP_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4),
                 3: ("RADIAL", 5), 4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8),
                 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
                 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
                 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16), 12: ("SIMPLE_DIVISION", 4),
                 13: ("DIVISION", 5), 14: ("SIMPLE_FISHEYE", 3), 15: ("FISHEYE", 4),
                 16: ("EUCM", 6), 17: ("EQUIRECTANGULAR", 2)}
_NAMES = {name: (model_id, count) for model_id, (name, count) in COLMAP_MODELS.items()}
_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3d_id", "<i8")])


@dataclass(frozen=True)
class ColmapCamera:
    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class ColmapImage:
    image_id: int
    name: str
    camera_id: int
    q_cam_world: NDArray[np.float64]  # w, x, y, z
    t_cam_world: NDArray[np.float64]
    point3d_ids: NDArray[np.int64]    # observed points (-1 entries removed)


@dataclass(frozen=True)
class ColmapModel:
    cameras: dict[int, ColmapCamera]
    images: list[ColmapImage]
    point_ids: NDArray[np.int64]      # sorted
    point_xyz: NDArray[np.float64]    # (N, 3), rows in point_ids order

    def points(self, ids: NDArray[np.int64]) -> NDArray[np.float64]:
        """World coordinates of the given point ids (ids missing from the model are skipped)."""
        pos = np.searchsorted(self.point_ids, ids)
        pos = np.clip(pos, 0, max(len(self.point_ids) - 1, 0))
        found = len(self.point_ids) > 0
        keep = (self.point_ids[pos] == ids) if found else np.zeros(len(ids), bool)
        return self.point_xyz[pos[keep]]


def find_model(source: Path) -> tuple[Path, str] | None:
    """The folder holding the model files and their extension, under ``source``."""
    for folder in (source, source / "sparse", source / "sparse" / "0"):
        for ext in (".bin", ".txt"):
            if all((folder / f"{name}{ext}").is_file()
                   for name in ("cameras", "images", "points3D")):
                return folder, ext
    return None


class _Bytes:
    """A cursor over a file's bytes with bounds-checked reads."""

    def __init__(self, path: Path) -> None:
        self.path, self.data, self.pos = path, path.read_bytes(), 0

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise SourceError(f"{self.path}: truncated at byte {self.pos}")
        values = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return values

    def count(self, item_size: int) -> int:
        (n,) = self.take("<Q")
        if n * item_size > len(self.data) - self.pos:
            raise SourceError(f"{self.path}: count {n} at byte {self.pos - 8} exceeds the file")
        return n

    def array(self, dtype: np.dtype, n: int) -> np.ndarray:
        size = dtype.itemsize * n
        if self.pos + size > len(self.data):
            raise SourceError(f"{self.path}: truncated at byte {self.pos}")
        out = np.frombuffer(self.data, dtype, n, self.pos)
        self.pos += size
        return out

    def string(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise SourceError(f"{self.path}: unterminated image name at byte {self.pos}")
        text = self.data[self.pos:end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return text


def _camera(path: Path, camera_id: int, model: str, width: int, height: int,
            params: list[float]) -> ColmapCamera:
    if model not in _NAMES:
        raise SourceError(f"{path}: camera {camera_id} has unknown model {model}")
    if len(params) != _NAMES[model][1]:
        raise SourceError(f"{path}: camera {camera_id} ({model}) needs {_NAMES[model][1]} "
                          f"parameters, has {len(params)}")
    return ColmapCamera(camera_id, model, width, height, tuple(params))


def _read_bin(folder: Path) -> ColmapModel:
    cursor = _Bytes(folder / "cameras.bin")
    cameras = {}
    for _ in range(cursor.count(24)):
        camera_id, model_id, width, height = cursor.take("<iiQQ")
        if model_id not in COLMAP_MODELS:
            raise SourceError(f"{cursor.path}: camera {camera_id} has unknown model id {model_id}")
        name, n = COLMAP_MODELS[model_id]
        cameras[camera_id] = _camera(cursor.path, camera_id, name, width, height,
                                     list(cursor.take(f"<{n}d")))
    cursor = _Bytes(folder / "images.bin")
    images = []
    for _ in range(cursor.count(64)):
        image_id, *pose, camera_id = cursor.take("<i7di")
        name = cursor.string()
        points = cursor.array(_POINT2D, cursor.count(_POINT2D.itemsize))
        ids = points["point3d_id"]
        images.append(ColmapImage(image_id, name, camera_id, np.array(pose[:4]),
                                  np.array(pose[4:]), ids[ids >= 0].astype(np.int64)))
    cursor = _Bytes(folder / "points3D.bin")
    n_points = cursor.count(43)
    point_ids, xyz = np.empty(n_points, np.int64), np.empty((n_points, 3))
    for k in range(n_points):
        point_id, x, y, z = cursor.take("<q3d")  # ids are < 2**63 in practice
        cursor.take("<3Bd")  # colour, reprojection error
        track = cursor.count(8)
        cursor.pos += 8 * track
        point_ids[k], xyz[k] = point_id, (x, y, z)
    return _model(cameras, images, point_ids, xyz)


def _rows(path: Path) -> list[tuple[int, list[str]]]:
    rows = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if line.strip().startswith("#"):
            continue
        rows.append((number, line.split()))
    return rows


def _read_txt(folder: Path) -> ColmapModel:
    cameras = {}
    path = folder / "cameras.txt"
    for number, fields in _rows(path):
        if not fields:
            continue
        try:
            camera_id = int(fields[0])
            cameras[camera_id] = _camera(path, camera_id, fields[1], int(fields[2]),
                                         int(fields[3]), [float(v) for v in fields[4:]])
        except (ValueError, IndexError):
            raise SourceError(f"{path}:{number}: expected CAMERA_ID MODEL WIDTH HEIGHT "
                              "PARAMS...") from None
    path = folder / "images.txt"
    rows = _rows(path)
    images = []
    # Two lines per image; the second (points) may be empty.
    for (number, head), (_, points) in zip(rows[0::2], rows[1::2]):
        try:
            values = [float(v) for v in head[1:8]]
            ids = np.array([int(v) for v in points[2::3]], dtype=np.int64)
            images.append(ColmapImage(int(head[0]), " ".join(head[9:]), int(head[8]),
                                      np.array(values[:4]), np.array(values[4:]), ids[ids >= 0]))
        except (ValueError, IndexError):
            raise SourceError(f"{path}:{number}: expected IMAGE_ID QW QX QY QZ TX TY TZ "
                              "CAMERA_ID NAME, then a line of X Y POINT3D_ID") from None
    path = folder / "points3D.txt"
    point_ids, xyz = [], []
    for number, fields in _rows(path):
        if not fields:
            continue
        try:
            if len(fields) < 4:
                raise ValueError("too few fields")
            point_ids.append(int(fields[0]))
            xyz.append([float(v) for v in fields[1:4]])
        except (ValueError, IndexError):
            raise SourceError(f"{path}:{number}: expected POINT3D_ID X Y Z ...") from None
    return _model(cameras, images, np.array(point_ids, np.int64),
                  np.array(xyz, float).reshape(-1, 3))


def _model(cameras: dict[int, ColmapCamera], images: list[ColmapImage],
           point_ids: NDArray[np.int64], xyz: NDArray[np.float64]) -> ColmapModel:
    order = np.argsort(point_ids)
    return ColmapModel(cameras, sorted(images, key=lambda im: im.name), point_ids[order],
                       xyz[order])


def read_model(folder: Path, ext: str) -> ColmapModel:
    """The model in ``folder`` (``ext`` is ``.bin`` or ``.txt``)."""
    try:
        return _read_bin(folder) if ext == ".bin" else _read_txt(folder)
    except (UnicodeDecodeError, struct.error, OverflowError) as exc:
        raise SourceError(f"{folder}: not a COLMAP {ext} model ({exc})") from None
