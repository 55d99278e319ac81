"""The generic import layout (``spec/import-layout.md``): a folder with ``sfmap-import.json``.

The manifest names the images, the poses file and its convention, the camera file, optional
per-frame depth, the datum of the poses' world frame and optional GNSS fixes. Everything is
explicit, so any mapping system can write it with a few lines of code.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sfmap_format import Datum, FormatError, Session
from sfmap_format.geodesy import ecef2geodetic
from sfmap_format.pose import invert_pose, pose_matrix, quat_xyzw_to_wxyz

from ..common.ply import read_ply_vertices
from ..common.textio import (
    contained,
    frame_number_times,
    image_files,
    numbered_frames,
    read_numeric,
    read_timed_list,
    safe_id,
)
from ..common.timeconv import seconds_to_ns
from ..depth.grids import backproject_depth_image, read_depth_image
from ..depth.visibility import visible_points
from ..georef.gnss import GnssReadError, read_fixes
from .base import ImportedDataset, ImportedFrame, SourceError
from .calibration import read_camera_file
from .kitti import kitti_pose_rows
from .tum import associate

__all__ = ["LAYOUT", "MANIFEST", "detect", "load"]

MANIFEST = "sfmap-import.json"
LAYOUT = "sfmap-import/1"
CONVENTIONS = ("camera_to_world", "world_to_camera")
#: The keys of ``poses`` (kept in the map's provenance; others are ignored).
POSE_KEYS = ("file", "convention", "format", "times", "rate_hz")


def detect(source: Path) -> bool:
    return (source / MANIFEST).is_file()


class _Manifest:
    """The parsed manifest, with errors that name the file and the key."""

    def __init__(self, source: Path) -> None:
        self.path = source / MANIFEST
        try:
            self.data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeError
            raise SourceError(f"{self.path}: not readable JSON "
                              f"({type(exc).__name__}: {str(exc)[:200]})") from None
        if not isinstance(self.data, dict) or self.data.get("layout") != LAYOUT:
            raise SourceError(f"{self.path}: 'layout' must be {LAYOUT!r}")

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = None) -> Any:
        """The value at ``key`` (dotted for nested: ``poses.file``), checked to be ``kind``."""
        value: Any = self.data
        for part in key.split("."):
            if not isinstance(value, dict):
                raise self.error(key, f"'{key.rsplit('.', 1)[0]}' must be an object")
            if part not in value:
                return default
            value = value[part]
        if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
            raise self.error(key, "has the wrong type (a boolean)")
        if not isinstance(value, kind):
            names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
            raise self.error(key, f"must be a {names}, not {type(value).__name__}")
        return value

    def file(self, source: Path, key: str, default: str | None = None) -> Path | None:
        """The file or folder named at ``key``, inside ``source`` (None when absent)."""
        name = self.get(key, str, default)
        return None if name is None else contained(source, name, f"'{key}'")

    def error(self, key: str, message: str) -> SourceError:
        return SourceError(f"{self.path}: '{key}': {message}")


def _datum(manifest: _Manifest) -> Datum | None:
    value = manifest.data.get("datum")
    if value is None:
        return None
    if value == "local":
        return Datum.local()
    try:
        if isinstance(value, dict) and "ecef_m" in value:
            lat, lon, h = ecef2geodetic(np.asarray(value["ecef_m"], dtype=float).reshape(3))
            return Datum(origin_lat_deg=float(lat), origin_lon_deg=float(lon),
                         origin_height_m=float(h))
        if isinstance(value, dict):
            return Datum(origin_lat_deg=float(value["lat_deg"]),
                         origin_lon_deg=float(value["lon_deg"]),
                         origin_height_m=float(value["height_m"]),
                         crs=str(value.get("crs", "EPSG:4979")))
    except (KeyError, TypeError, ValueError, FormatError) as exc:
        raise manifest.error("datum", f"expected lat_deg/lon_deg/height_m, ecef_m or 'local' "
                                      f"({exc})") from None
    raise manifest.error("datum", "expected lat_deg/lon_deg/height_m, ecef_m or 'local'")


def _image_times(source: Path, manifest: _Manifest, images: list[Path], warnings: list[str]
                 ) -> np.ndarray:
    """Seconds per image: from ``images.txt`` (``timestamp path``), KITTI-style numbered
    frames (``times.txt``, else 10 Hz with a warning) or file stems read as seconds."""
    listing = source / "images.txt"
    if listing.is_file():
        by_name = {Path(name).name: t for t, name in read_timed_list(listing)}
        missing = [p.name for p in images if p.name not in by_name]
        if missing:
            raise SourceError(f"{listing}: no timestamp for {missing[0]} "
                              f"(and {len(missing) - 1} more)")
        return np.array([by_name[p.name] for p in images])
    numbers = numbered_frames([p.stem for p in images])
    if numbers is not None:
        seconds, notes = frame_number_times(numbers, source / "times.txt")
        warnings.extend(f"{source}: {note}" for note in notes)
        return seconds
    try:
        return np.array([float(p.stem) for p in images])
    except ValueError:
        raise manifest.error("poses", "TUM poses need image names that are timestamps in "
                                      "seconds, or an images.txt listing 'timestamp path'"
                             ) from None


def _poses(source: Path, manifest: _Manifest, images: list[Path], tolerance: float,
           drops: list[tuple[str, str]], warnings: list[str]
           ) -> list[tuple[Path, float, np.ndarray]]:
    """(image, seconds, T_world_cam) per posed image."""
    pose_path = manifest.file(source, "poses.file")
    if pose_path is None:
        raise manifest.error("poses", "needs a 'file'")
    convention = manifest.get("poses.convention", str)
    if convention not in CONVENTIONS:
        raise manifest.error("poses.convention", f"must be one of {', '.join(CONVENTIONS)} "
                                                 "(never guessed)")
    kind = manifest.get("poses.format", str, "tum")
    out = []
    if kind == "kitti":
        matrices = kitti_pose_rows(pose_path)
        if len(matrices) != len(images):
            raise SourceError(f"{pose_path}: {len(matrices)} pose rows for {len(images)} images "
                              "(KITTI rows pair with the images in name order)")
        times_path = manifest.file(source, "poses.times")
        if times_path is not None:
            times = read_numeric(times_path, 1)[:, 0]
            if len(times) != len(images):
                raise SourceError(f"{times_path}: {len(times)} times for {len(images)} images")
        else:
            rate = float(manifest.get("poses.rate_hz", (int, float), 10.0))
            if not 0 < rate < 1e6:
                raise manifest.error("poses.rate_hz", f"{rate} is not a frame rate in Hz")
            times = np.arange(len(images)) / rate
            warnings.append(f"{pose_path}: no 'times'; timestamps are index / {rate} Hz")
        out = list(zip(images, times, matrices))
    elif kind == "tum":
        table = read_numeric(pose_path, 8)
        image_times = _image_times(source, manifest, images, warnings)
        index = associate(image_times, table[:, 0], tolerance)
        for image, t, j in zip(images, image_times, index):
            if j < 0:
                drops.append((image.name, f"no pose within {tolerance} s"))
                continue
            q = quat_xyzw_to_wxyz(table[j, 4:8])
            norm = np.linalg.norm(q)
            if not 0.99 < norm < 1.01:
                drops.append((image.name, "quaternion is not unit norm"))
                continue
            out.append((image, float(t), pose_matrix(table[j, 1:4], q / norm)))
    else:
        raise manifest.error("poses.format", "must be 'tum' or 'kitti'")
    if convention == "world_to_camera":
        out = [(image, t, invert_pose(T)) for image, t, T in out]
    return out


def _depth_loader(path: Path, encoding: str, unit_m: float, camera: Any):
    def load_points() -> np.ndarray:
        return backproject_depth_image(read_depth_image(path, encoding, unit_m), camera)
    return load_points


@dataclass(frozen=True)
class Options:
    """What the generic importer takes besides the folder (``sfmap build --format generic``)."""

    #: pose association tolerance, seconds (default: the layout's tolerance_s, else 0.02)
    tolerance: float | None = None
    #: the session's id (default: the layout's, else the folder name)
    session_id: str | None = None


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    tolerance, session_id = options.tolerance, options.session_id
    manifest = _Manifest(source)
    warnings: list[str] = []
    drops: list[tuple[str, str]] = []
    camera_file = manifest.file(source, "camera")
    if camera_file is None:
        raise manifest.error("camera", "needs a camera file (JSON or OpenCV YAML)")
    camera = read_camera_file(camera_file)
    image_dir = manifest.file(source, "images", "images")
    if not image_dir.is_dir():
        raise manifest.error("images", f"{image_dir} is not a folder")
    images = image_files(image_dir)
    if not images:
        raise SourceError(f"{image_dir}: no JPEG or PNG images")
    tolerance = float(manifest.get("tolerance_s", (int, float), 0.02)
                      if tolerance is None else tolerance)
    if not 0 <= tolerance < 1e6:
        raise manifest.error("tolerance_s", f"{tolerance} is not a tolerance in seconds")
    posed = _poses(source, manifest, images, tolerance, drops, warnings)
    depth = manifest.get("depth", dict)
    if depth is not None:
        encoding = manifest.get("depth.encoding", str)
        if encoding not in ("npy", "png16"):
            raise manifest.error("depth.encoding", "must be 'npy' (float metres) or 'png16'")
        unit_m = float(manifest.get("depth.unit_m", (int, float), 1.0))
        if encoding == "png16" and "unit_m" not in depth:
            raise manifest.error("depth.unit_m", "png16 depth needs its unit in metres")
        if not 0 < unit_m < 1e6:
            raise manifest.error("depth.unit_m", f"{unit_m} is not a unit in metres")
        depth_dir = manifest.file(source, "depth.folder", "depth")
    fixes = None
    gnss_path = manifest.file(source, "gnss")
    if gnss_path is not None:
        try:
            fixes = read_fixes(gnss_path)
        except GnssReadError as exc:
            raise SourceError(str(exc)) from None
    try:
        session = Session(
            session_id=safe_id(session_id or manifest.get("session.id", str) or source.name),
            name=manifest.get("session.name", str, source.name),
            sensor=manifest.get("session.sensor", str, ""), source=str(source),
            time_system=manifest.get("session.time_system", str, "unknown"))
    except FormatError as exc:
        raise manifest.error("session", str(exc)) from None

    points_path = manifest.file(source, "points")
    cloud = None if points_path is None else read_ply_vertices(points_path)

    def frames() -> Iterator[ImportedFrame]:
        for image, seconds, T in posed:
            loader = None
            if depth is not None:
                suffix = ".npy" if encoding == "npy" else ".png"
                loader = _depth_loader(depth_dir / f"{image.stem}{suffix}", encoding, unit_m,
                                       camera)
            elif cloud is not None:
                loader = functools.partial(visible_points, cloud, T, camera)
            yield ImportedFrame(name=safe_id(f"{session.session_id}-{image.stem}"),
                                timestamp_ns=seconds_to_ns(seconds, "frame time"),
                                T_world_cam=T, image_path=image, depth_points=loader)

    scale = manifest.get("scale", str)
    if scale not in (None, "metric", "unknown"):
        raise manifest.error("scale", "must be 'metric' or 'unknown'")
    datum = _datum(manifest)
    if scale == "unknown" and datum is not None and datum.is_geodetic:
        raise manifest.error("scale", "'unknown' contradicts the geodetic 'datum' (metres)")
    # metres are implied by depth in metres, GNSS fixes or a geodetic datum; else not stated
    metric = scale == "metric" if scale is not None else (
        depth is not None or fixes is not None or (datum is not None and datum.is_geodetic)
        or None)
    return ImportedDataset(format="generic", metric_scale=metric,
                           cameras=[camera], session=session, frames=frames(),
                           frame_count=len(posed), time_system=session.time_system, drops=drops,
                           warnings=warnings, datum=datum, fixes=fixes,
                           sparse_depth=depth is None and cloud is not None,
                           parameters={"tolerance_s": tolerance,
                                       "points": None if cloud is None else len(cloud),
                                       "poses": {k: manifest.get(f"poses.{k}", (str, int, float))
                                                 for k in POSE_KEYS
                                                 if k in manifest.data["poses"]}})
