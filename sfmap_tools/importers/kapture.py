"""kapture 1.1: ``sensors/sensors.txt``, ``rigs.txt``, ``trajectories.txt``,
``records_camera.txt`` and optionally ``records_depth.txt`` and ``records_gnss.txt``; image and
depth files under ``sensors/records_data`` (or ``--images DIR``).

Conventions: trajectories are world-to-device (``qw qx qy qz tx ty tz``); a device is a sensor
or a rig, and ``rigs.txt`` gives each sensor's pose relative to its rig as sensor-from-rig, so
``T_cam_world = T_cam_rig @ T_rig_world`` and the sfmap pose is its inverse. Camera parameters
follow COLMAP's models and half-integer pixel centres (moved by -0.5 px). Depth maps are
kapture's raw float32 metres (``.depth``, H x W); a depth sensor that is not the camera is
moved into it through the rig. GNSS records (``x, y, z`` in the sensor's CRS, EPSG:4326 by
default, i.e. lon, lat, alt) become fixes for ``--georef``. An image without a depth map
takes, from ``reconstruction/points3d.txt`` (``X, Y, Z, R, G, B`` in the world), the points
``observations.txt`` says it observed (``point3d_id, [keypoints_type,] [image_path,
feature_id]*``, the point id being its row in points3d.txt), or without that file the points
it sees (:func:`sfmap_tools.depth.visibility.visible_points`). Timestamps are integers in a unit
the dataset chooses: ``time_unit_s`` says which (default 1e-9, nanoseconds).
"""

from __future__ import annotations

import functools
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
from pyproj import Transformer
from pyproj.exceptions import CRSError

from sfmap_format import Camera, Session
from sfmap_format.pose import invert_pose, pose_matrix

from ..common.textio import leaves_folder, listed_file, read_table, require_file, safe_id
from ..depth.grids import backproject_depth
from ..depth.visibility import points_in_front, visible_points
from ..georef.gnss import GnssFixes
from .base import DepthUnavailable, ImportedDataset, ImportedFrame, SourceError
from .colmap import sfmap_camera
from .colmap_model import ColmapCamera

__all__ = ["detect", "load"]


def detect(source: Path) -> bool:
    return (source / "sensors" / "sensors.txt").is_file() and (
        source / "sensors" / "records_camera.txt").is_file()


def _rows(path: Path, width: int | None = None) -> list[tuple[int, list[str]]]:
    rows = read_table(path, separator=",")
    for number, fields in rows:
        if width is not None and len(fields) < width:
            raise SourceError(f"{path}:{number}: expected {width} comma-separated fields")
    return rows


def _pose(path: Path, number: int, values: list[str]) -> np.ndarray:
    try:
        q = np.array([float(v) for v in values[:4]])
        t = np.array([float(v) for v in values[4:7]])
    except ValueError:
        raise SourceError(f"{path}:{number}: pose is not numbers") from None
    norm = np.linalg.norm(q)
    if not 0.99 < norm < 1.01:
        raise SourceError(f"{path}:{number}: quaternion norm {norm:.4f} is not 1")
    return pose_matrix(t, q / norm)


def _sensors(path: Path) -> tuple[dict[str, Camera], dict[str, Camera], dict[str, str],
                                 dict[str, str]]:
    """Cameras, depth sensors (both as sfmap cameras), GNSS sensors' CRS, and why a camera
    sensor could not become an sfmap camera, by sensor id."""
    cameras, depths, gnss, refused = {}, {}, {}, {}
    for number, fields in _rows(path, 3):
        sensor_id, kind, params = fields[0], fields[2], fields[3:]
        if kind in ("camera", "depth"):
            try:
                camera = sfmap_camera(ColmapCamera(0, params[0], int(params[1]), int(params[2]),
                                                   tuple(float(v) for v in params[3:])))
            except (IndexError, ValueError, SourceError) as exc:
                refused[sensor_id] = f"{path.name}:{number}: sensor {sensor_id}: {exc}"
                continue
            camera = Camera(camera_id=safe_id(sensor_id), model=camera.model, width=camera.width,
                            height=camera.height, params=camera.params)
            (cameras if kind == "camera" else depths)[sensor_id] = camera
        elif kind == "gnss":
            gnss[sensor_id] = params[0] if params and params[0] else "EPSG:4326"
    return cameras, depths, gnss, refused


def _rigs(path: Path) -> dict[str, tuple[str, np.ndarray]]:
    """sensor id -> (rig id, T_sensor_rig)."""
    if not path.is_file():
        return {}
    return {fields[1]: (fields[0], _pose(path, number, fields[2:]))
            for number, fields in _rows(path, 9)}


def _trajectories(path: Path) -> dict[tuple[int, str], np.ndarray]:
    """(timestamp, device) -> T_device_world."""
    out = {}
    for number, fields in _rows(require_file(path, "kapture trajectories.txt"), 9):
        out[(_timestamp(path, number, fields[0]), fields[1])] = _pose(path, number, fields[2:])
    return out


def _timestamp(path: Path, number: int, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise SourceError(f"{path}:{number}: timestamp {text!r} is not an integer") from None


def units_to_ns(count: int, unit_s: float) -> int:
    """``count`` timestamp units of ``unit_s`` seconds as integer nanoseconds, exactly for
    decimal units (1e-9, 1e-6, 1e-3, 1): integer arithmetic, never through float64."""
    ns_per_unit = Fraction(repr(float(unit_s))) * 10 ** 9
    return round(count * ns_per_unit)


def _T_sensor_world(sensor: str, timestamp: int, trajectories: dict, rigs: dict
                    ) -> np.ndarray | None:
    if (timestamp, sensor) in trajectories:
        return trajectories[(timestamp, sensor)]
    if sensor in rigs:
        rig, T_sensor_rig = rigs[sensor]
        if (timestamp, rig) in trajectories:
            return T_sensor_rig @ trajectories[(timestamp, rig)]
    return None


def _fixes(path: Path, crs_by_sensor: dict[str, str], unit_s: float) -> GnssFixes | None:
    if not path.is_file() or not crs_by_sensor:
        return None
    times, lat, lon, height, dop = [], [], [], [], []
    for number, fields in _rows(path, 5):
        sensor = fields[1]
        if sensor not in crs_by_sensor:
            continue
        t = _timestamp(path, number, fields[0])
        try:
            x, y, z = (float(v) for v in fields[2:5])
            d = float(fields[6]) if len(fields) > 6 and fields[6] else 0.0
        except ValueError:
            raise SourceError(f"{path}:{number}: expected timestamp, device, x, y, z, utc, "
                              "dop") from None
        try:
            to_wgs84 = Transformer.from_crs(crs_by_sensor[sensor], "EPSG:4979", always_xy=True)
        except CRSError as exc:
            raise SourceError(f"{path}:{number}: GNSS sensor {sensor} has a CRS pyproj does "
                              f"not know ({crs_by_sensor[sensor][:40]!r}: {str(exc)[:120]})"
                              ) from None
        la_lo_h = to_wgs84.transform(x, y, z)
        times.append(units_to_ns(t, unit_s))
        lon.append(la_lo_h[0])
        lat.append(la_lo_h[1])
        height.append(la_lo_h[2])
        dop.append(d)
    if not times:
        return None
    sigma = np.where(np.asarray(dop) > 0, np.asarray(dop) * 1.0, 5.0)
    return GnssFixes.from_columns(times, lat, lon, height, sigma, 2 * sigma, source=str(path))


@dataclass(frozen=True)
class Options:
    """What the kapture importer takes besides the folder (``sfmap build --format kapture``)."""

    #: the folder the records' image paths are relative to (default: sensors/records_data)
    images: Path | None = None
    #: seconds per timestamp unit
    time_unit_s: float = 1e-9
    #: the session's id (default: the folder name)
    session_id: str | None = None


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    images, time_unit_s, session_id = options.images, options.time_unit_s, options.session_id
    sensors_dir = source / "sensors"
    cameras, depth_sensors, gnss, refused = _sensors(require_file(sensors_dir / "sensors.txt",
                                                         "kapture sensors.txt"))
    rigs = _rigs(sensors_dir / "rigs.txt")
    trajectories = _trajectories(sensors_dir / "trajectories.txt")
    data_dir = images or sensors_dir / "records_data"
    depth_dir = sensors_dir / "records_data"  # --images moves the images, never the depth
    depth_records: dict[int, list[tuple[str, str]]] = defaultdict(list)
    depth_path = sensors_dir / "records_depth.txt"
    if depth_path.is_file():
        for number, fields in _rows(depth_path, 3):
            if fields[1] in depth_sensors:
                depth_records[_timestamp(depth_path, number, fields[0])].append(
                    (fields[1], fields[2]))
    drops: list[tuple[str, str]] = []
    selected = []
    records = sensors_dir / "records_camera.txt"
    for number, fields in _rows(records, 3):
        timestamp = _timestamp(records, number, fields[0])
        sensor, relative = fields[1], fields[2]
        if sensor in refused:
            drops.append((relative, refused[sensor]))
            continue
        if leaves_folder(relative):
            drops.append((relative, "its path points outside records_data"))
            continue
        if sensor not in cameras:
            drops.append((relative, f"sensor {sensor} is not a camera in sensors.txt"))
            continue
        T = _T_sensor_world(sensor, timestamp, trajectories, rigs)
        if T is None:
            drops.append((relative, "no trajectory entry for its timestamp and device"))
            continue
        selected.append((timestamp, sensor, relative, invert_pose(T)))
    used = sorted({s for _, s, _, _ in selected})
    session = Session(session_id=safe_id(session_id or source.name), name=source.name,
                      sensor=f"kapture ({', '.join(used)})", source=str(source))
    cloud = _points3d(source / "reconstruction" / "points3d.txt")
    observed = _observations(source / "reconstruction" / "observations.txt", len(cloud))

    def frames() -> Iterator[ImportedFrame]:
        for timestamp, sensor, relative, T_world_cam in selected:
            camera = cameras[sensor]
            loader = _depth_loader(camera, sensor, depth_records.get(timestamp, []),
                                   depth_sensors, rigs, depth_dir)
            if loader is None and len(cloud):
                loader = (functools.partial(visible_points, cloud, T_world_cam, camera)
                          if observed is None else functools.partial(
                              points_in_front, cloud[observed.get(relative, [])], T_world_cam))
            yield ImportedFrame(name=safe_id(str(Path(relative).with_suffix(""))),
                                timestamp_ns=units_to_ns(timestamp, time_unit_s),
                                T_world_cam=T_world_cam, image_path=data_dir / relative,
                                depth_points=loader, camera_id=camera.camera_id)

    return ImportedDataset(format="kapture", cameras=[cameras[s] for s in used],
                           session=session, frames=frames(), frame_count=len(selected),
                           drops=drops, fixes=_fixes(sensors_dir / "records_gnss.txt", gnss,
                                                     time_unit_s),
                           sparse_depth=len(cloud) > 0 and not depth_records,
                           parameters={"records": str(data_dir), "time_unit_s": time_unit_s,
                                       "points3d": len(cloud)})


def _points3d(path: Path) -> np.ndarray:
    """The world points (N, 3) of ``reconstruction/points3d.txt`` (none without the file)."""
    if not listed_file(path):
        return np.zeros((0, 3))
    points = []
    for number, fields in _rows(path, 3):
        try:
            points.append([float(v) for v in fields[:3]])
        except ValueError:
            raise SourceError(f"{path}:{number}: X, Y, Z are not numbers") from None
    return np.asarray(points, np.float64).reshape(-1, 3)


def _observations(path: Path, points: int) -> dict[str, list[int]] | None:
    """Point rows each image observed, by image path (None without the file)."""
    if not listed_file(path):
        return None
    observed: dict[str, list[int]] = defaultdict(list)
    for number, fields in _rows(path, 1):
        pairs = fields[1:] if len(fields) % 2 else fields[2:]  # kapture 1.0 / 1.1
        try:
            point = int(fields[0])
        except ValueError:
            raise SourceError(f"{path}:{number}: point3d_id {fields[0][:40]!r} is not an "
                              "integer") from None
        if not 0 <= point < points:
            raise SourceError(f"{path}:{number}: point3d_id {point} is not a row of "
                              f"points3d.txt ({points} points)")
        for image in pairs[0::2]:
            observed[image].append(point)
    return observed


def _depth_loader(camera: Camera, camera_sensor: str, candidates: list[tuple[str, str]],
                  depth_sensors: dict[str, Camera], rigs: dict, data_dir: Path):
    """Points from the first readable depth map of this timestamp, in the camera's frame.
    A depth sensor registered to the camera (same rig pose and intrinsics) is tried first."""
    if not candidates:
        return None

    def registered(item: tuple[str, str]) -> bool:
        sensor = depth_sensors[item[0]]
        same_pose = (item[0] in rigs and camera_sensor in rigs
                     and np.allclose(rigs[item[0]][1], rigs[camera_sensor][1]))
        return same_pose and sensor.params == camera.params

    ordered = sorted(candidates, key=lambda item: not registered(item))

    def load_points() -> np.ndarray:
        reasons = []
        for sensor_id, relative in ordered:
            sensor = depth_sensors[sensor_id]
            if leaves_folder(relative):
                reasons.append(f"depth path {relative} points outside records_data")
                continue
            path = data_dir / relative
            expected = sensor.width * sensor.height * 4
            if not listed_file(path):
                reasons.append(f"depth file missing ({relative})")
                continue
            if path.stat().st_size != expected:
                reasons.append(f"depth file {relative} is {path.stat().st_size} bytes, sensor "
                               f"{sensor_id} ({sensor.width}x{sensor.height} float32) needs "
                               f"{expected}")
                continue
            depth = np.fromfile(path, dtype="<f4").reshape(sensor.height, sensor.width)
            T_cam_depth = None
            if sensor_id in rigs and camera_sensor in rigs:
                T_cam_depth = rigs[camera_sensor][1] @ invert_pose(rigs[sensor_id][1])
            return backproject_depth(depth, sensor, T_cam_depth)
        raise DepthUnavailable("; ".join(reasons))
    return load_points
