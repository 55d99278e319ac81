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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sfmap_format import Camera, Datum, DescriptorSetInfo, FormatError, ModelCard, Session
from sfmap_format.geodesy import ecef2geodetic
from sfmap_format.pose import pose_matrix, quat_xyzw_to_wxyz

from ..common.imageio import decode_image_bytes, read_image
from ..common.textio import read_numeric, safe_id, timed_images
from ..common.timeconv import seconds_to_ns
from ..depth.grids import backproject_depth
from .base import ImportedDataset, ImportedFrame, SourceError
from .calibration import read_opencv_matrix
from .safe_pickle import load_pickle
from .tum import associate

__all__ = ["detect", "load"]

MAP_FILE = "sf_map.pkl"
GRID_SCALE = 8


def detect(source: Path) -> bool:
    return (source / MAP_FILE).is_file() or (
        (source / "poses_post.txt").is_file() and (source / "depth_video.pkl").is_file())


def _numbers(value: Any, what: str, origin: str, size: int | tuple[int, ...] | None = None
             ) -> np.ndarray:
    """A pickled field as finite float64 numbers; a wrong type or size names the field."""
    if isinstance(value, np.ndarray) and value.dtype.kind not in "biuf":
        raise SourceError(f"{origin}: '{what}' holds {value.dtype} values, not numbers")
    if value is None or isinstance(value, (str, bytes, bytearray, dict)):
        raise SourceError(f"{origin}: '{what}' is a {type(value).__name__}, not numbers")
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise SourceError(f"{origin}: '{what}' is a {type(value).__name__}, not "
                          "numbers") from None
    sizes = (size,) if isinstance(size, int) else size
    if sizes is not None and array.size not in sizes:
        raise SourceError(f"{origin}: '{what}' has {array.size} values, expected "
                          f"{' or '.join(map(str, sizes))}")
    if not np.all(np.isfinite(array)):
        raise SourceError(f"{origin}: '{what}' holds NaN or infinite values")
    return array


def _encoded_list(value: Any, what: str, origin: str) -> list[Any]:
    """A list of encoded files (bytes or 1-D uint8 arrays), checked without copying them."""
    if not isinstance(value, (list, tuple)):
        raise SourceError(f"{origin}: '{what}' is a {type(value).__name__}, expected a list "
                          "of encoded images")
    for i, item in enumerate(value):
        if not (isinstance(item, (bytes, bytearray))
                or (isinstance(item, np.ndarray) and item.dtype == np.uint8 and item.ndim == 1)):
            raise SourceError(f"{origin}: '{what}'[{i}] is a {type(item).__name__}, not "
                              "encoded bytes")
    return list(value)


def _as_bytes(item: bytes | bytearray | np.ndarray) -> bytes:
    return item.tobytes() if isinstance(item, np.ndarray) else bytes(item)


def _check_not_shared(lists: list[list[Any]], origin: Path) -> None:
    """Refuse a pickle whose frames reference the same bytes many times (output bomb)."""
    held = sum(len(item) for items in lists for item in items)
    if held > 2 * origin.stat().st_size + (1 << 20):
        raise SourceError(f"{origin}: its frames hold {held} bytes of images and depth, more "
                          "than the file's size: the same bytes are referenced repeatedly "
                          "(a damaged or crafted pickle)")


def _plain_metadata(value: Any, origin: str) -> dict[str, Any]:
    """``vpr_model`` as a dict of JSON scalars and short lists (the model card's fields)."""
    if value is None:
        return {}
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise SourceError(f"{origin}: 'vpr_model' is a {type(value).__name__}, expected a dict "
                          "of names and values")
    scalar = (str, int, float, bool)
    out: dict[str, Any] = {}
    for key, item in value.items():
        if isinstance(item, (list, tuple)) and all(
                isinstance(v, scalar) and not (isinstance(v, float) and not np.isfinite(v))
                for v in item):
            out[key] = list(item)
        elif isinstance(item, scalar) and not (isinstance(item, float) and not np.isfinite(item)):
            out[key] = item
        else:
            raise SourceError(f"{origin}: 'vpr_model' field {key!r} is a "
                              f"{type(item).__name__}, not a value")
    return out


def _extrinsic(source: Path, extrinsic: Path | None, fallback: Any) -> np.ndarray:
    """``i_T_c`` from the given YAML, a single ``*.yaml`` in SRC, or the pickle's ``Tic``."""
    if extrinsic is None:
        candidates = sorted(source.glob("*.yaml"))
        if len(candidates) == 1:
            extrinsic = candidates[0]
    if extrinsic is not None:
        T = read_opencv_matrix(extrinsic, "i_T_c", (4, 4))
    elif fallback is not None:
        T = _numbers(fallback, "Tic", str(source), 16).reshape(4, 4)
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
    elif stored is not None:
        values = _numbers(stored, "calib", str(source), (4, 8)).ravel()
    else:
        raise SourceError(f"{source}: no intrinsics in the map; pass --calib FILE (SF-Loc "
                          "calib txt: fx fy cx cy [k1 k2 p1 p2])")
    return np.pad(values, (0, 8 - len(values)))


def _cameras(calib: np.ndarray, width: int, height: int, origin: str) -> tuple[Camera, Camera]:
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
        raise SourceError(f"{origin}: SF-Loc intrinsics: {exc}") from None
    return camera, grid


def _poses(rows: Any, i_T_c: np.ndarray, origin: str) -> np.ndarray:
    rows = _numbers(rows, "poses", origin)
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


def _datum(xyz_ref: Any, origin: str) -> Datum | None:
    if xyz_ref is None:
        return None
    ecef = _numbers(xyz_ref, "xyz_ref", origin, 3).ravel()
    if not 6.2e6 < np.linalg.norm(ecef) < 6.5e6:
        raise SourceError(f"{origin}: 'xyz_ref' {ecef.tolist()} is not an ECEF point near the "
                          "Earth's surface; pass --local to build without a datum")
    lat, lon, h = ecef2geodetic(ecef)
    return Datum(origin_lat_deg=float(lat), origin_lon_deg=float(lon), origin_height_m=float(h))


def _descriptor_set(data: dict, count: int, origin: str
                    ) -> tuple[DescriptorSetInfo | None, np.ndarray | None]:
    if data.get("descriptor") is None:
        return None, None
    matrix = _numbers(data["descriptor"], "descriptor", origin)
    if matrix.size == 0:
        return None, None
    if matrix.size % count or (matrix.ndim == 2 and len(matrix) != count):
        raise SourceError(f"{origin}: 'descriptor' has {matrix.size} values, not a row for "
                          f"each of the {count} frames")
    matrix = matrix.reshape(count, -1)
    norms = np.linalg.norm(matrix, axis=1, keepdims=True)
    if not np.all((norms > 1e-150) & np.isfinite(norms)):
        raise SourceError(f"{origin}: descriptor rows must be finite and non-zero")
    model = _plain_metadata(data.get("vpr_model"), origin)
    name = str(model.get("method", "sfloc-vpr"))
    card = ModelCard(name=name, version=str(model.get("backbone", "unknown")),
                     dim=matrix.shape[1], preprocessing={
                         k: v for k, v in model.items() if k not in ("method", "backbone")},
                     description="imported from an SF-Loc sf_map.pkl; weights digest unknown")
    return DescriptorSetInfo(name=safe_id(name), card=card), (matrix / norms).astype(np.float32)


def _load_map(source: Path, extrinsic: Path | None, calib: Path | None) -> ImportedDataset:
    path = source / MAP_FILE
    data = load_pickle(path)
    if not isinstance(data, dict):
        raise SourceError(f"{path}: expected a dict")
    missing = [k for k in ("image", "disps", "poses", "tstamps") if k not in data]
    if missing:
        raise SourceError(f"{path}: missing keys {', '.join(missing)}")
    images = _encoded_list(data["image"], "image", str(path))
    disps = _encoded_list(data["disps"], "disps", str(path))
    _check_not_shared([images, disps], path)
    tstamps = _numbers(data["tstamps"], "tstamps", str(path)).ravel()
    T = _poses(data["poses"], _extrinsic(source, extrinsic, None), str(path))
    if not (len(images) == len(disps) == len(tstamps) == len(T)):
        raise SourceError(f"{path}: {len(images)} images, {len(disps)} depth maps, "
                          f"{len(tstamps)} times and {len(T)} poses; they must agree")
    if not images:
        raise SourceError(f"{path}: the map has no frames")
    first = decode_image_bytes(_as_bytes(images[0]), cv2.IMREAD_GRAYSCALE)
    if first is None:
        raise SourceError(f"{path}: image 0 is not a JPEG")
    camera, grid = _cameras(_calib(source, calib, data.get("calib")), first.shape[1],
                            first.shape[0], str(path))
    info, matrix = _descriptor_set(data, len(T), str(path))
    session = Session(session_id=safe_id(source.name), name=source.name,
                      sensor="SF-Loc map frames", source=str(path))

    def frames() -> Iterator[ImportedFrame]:
        for i in range(len(T)):
            yield ImportedFrame(
                name=f"{session.session_id}-{i:06d}",
                timestamp_ns=seconds_to_ns(float(tstamps[i]), "frame time"),
                T_world_cam=T[i], image_path=path, image_jpeg=_as_bytes(images[i]),
                depth_points=_png_depth(_as_bytes(disps[i]), grid),
                descriptors={info.name: matrix[i]} if info is not None else {})

    return ImportedDataset(format="sfloc", metric_scale=True,
                           cameras=[camera], session=session, frames=frames(),
                           frame_count=len(T), datum=_datum(data.get("xyz_ref"), str(path)),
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


def _keyframes(stamps: dict, disps: dict, origin: str
               ) -> tuple[list[int], np.ndarray, dict[int, np.ndarray]]:
    """Keyframe indices, their times and inverse-depth grids, with every type checked."""
    keys = []
    for key in stamps:
        if not isinstance(key, (int, np.integer)) or isinstance(key, bool):
            raise SourceError(f"{origin}: keyframe index {key!r} is not an integer")
        keys.append(int(key))
    keys.sort()
    times = np.array([_numbers(stamps[k], f"stamps[{k}]", origin, 1).item() for k in keys])
    grids = {}
    for k in keys:
        disp = disps.get(k)
        if disp is None:
            raise SourceError(f"{origin}: keyframe {k} has a time but no 'disps' entry")
        grid = _numbers(disp, f"disps[{k}]", origin)
        if grid.ndim != 2:
            raise SourceError(f"{origin}: 'disps'[{k}] has shape {grid.shape}, expected a 2-D "
                              "inverse-depth grid")
        grids[k] = grid
    return keys, times, grids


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
    if not isinstance(data, dict) or not isinstance(data.get("disps"), dict) \
            or not isinstance(data.get("stamps"), dict):
        raise SourceError(f"{path}: expected a dict with 'disps' and 'stamps', each a dict "
                          "keyed by keyframe index")
    keys, stamps, disps = _keyframes(data["stamps"], data["disps"], str(path))
    i_T_c = _extrinsic(source, extrinsic, data.get("Tic"))
    table = read_numeric(source / "poses_post.txt", 8)
    T_all = _poses(table[:, 1:8], i_T_c, str(source / "poses_post.txt"))
    if images is None:
        raise SourceError(f"{source}: poses_post.txt + depth_video.pkl need --images DIR "
                          "(the keyframe images)")
    image_times, image_paths = _image_list(images)
    first, reason = read_image(image_paths[0], cv2.IMREAD_GRAYSCALE)
    if first is None:
        raise SourceError(f"{image_paths[0]}: {reason}")
    camera, grid = _cameras(_calib(source, calib, data.get("calib")), first.shape[1],
                            first.shape[0], str(path))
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
                                depth_points=_inverse_depth(disps[key], grid))

    return ImportedDataset(format="sfloc", metric_scale=True,
                           cameras=[camera], session=session, frames=frames(),
                           frame_count=len(selected), drops=drops,
                           datum=_datum(data.get("xyz_ref"), str(path)),
                           grid_cameras={camera.camera_id: grid},
                           parameters={"file": str(path), "tolerance_s": tolerance})


@dataclass(frozen=True)
class Options:
    """What the sfloc importer takes besides the folder (``sfmap build --format sfloc``)."""

    #: OpenCV YAML with i_T_c (camera-to-IMU)
    extrinsic: Path | None = None
    #: calib txt (fx fy cx cy [k1 k2 p1 p2]) when the map has none
    calib: Path | None = None
    #: the keyframe images of a depth_video folder
    images: Path | None = None
    #: image-to-pose association tolerance, seconds
    tolerance: float = 0.005


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    extrinsic, calib, images, tolerance = (options.extrinsic, options.calib, options.images,
                                           options.tolerance)
    if (source / MAP_FILE).is_file():
        return _load_map(source, extrinsic, calib)
    return _load_video(source, extrinsic, calib, images, tolerance)
