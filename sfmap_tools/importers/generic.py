"""The generic import layout (``spec/import-layout.md``): a folder with ``sfmap-import.json``.

The manifest names the images, the poses file and its convention, the camera file, optional
per-frame depth, the datum of the poses' world frame and optional GNSS fixes. Everything is
explicit, so any mapping system can write it with a few lines of code.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sfmap_format import Datum, FormatError, Session
from sfmap_format.geodesy import ecef2geodetic
from sfmap_format.pose import invert_pose, pose_matrix, quat_xyzw_to_wxyz

from ..gnss import GnssReadError, read_fixes
from ..timeconv import seconds_to_ns
from .base import ImportedDataset, ImportedFrame, SourceError
from .calibration import read_camera_file
from .depth import backproject_depth_image, read_depth_image
from .kitti import kitti_pose_rows
from .textio import (
    IMAGE_SUFFIXES,
    frame_number_times,
    numbered_frames,
    read_numeric,
    read_timed_list,
    safe_id,
)
from .tum import associate

__all__ = ["LAYOUT", "MANIFEST", "detect", "load"]

MANIFEST = "sfmap-import.json"
LAYOUT = "sfmap-import/1"
CONVENTIONS = ("camera_to_world", "world_to_camera")


def detect(source: Path) -> bool:
    return (source / MANIFEST).is_file()


class _Manifest:
    """The parsed manifest, with errors that name the file and the key."""

    def __init__(self, source: Path) -> None:
        self.path = source / MANIFEST
        try:
            self.data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise SourceError(f"{self.path}: not readable JSON ({exc})") from None
        if not isinstance(self.data, dict) or self.data.get("layout") != LAYOUT:
            raise SourceError(f"{self.path}: 'layout' must be {LAYOUT!r}")

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = None) -> Any:
        value = self.data.get(key, default)
        if value is not default and not isinstance(value, kind):
            raise SourceError(f"{self.path}: '{key}' has the wrong type")
        return value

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
    spec = manifest.get("poses", dict)
    if spec is None or "file" not in spec:
        raise manifest.error("poses", "needs a 'file'")
    convention = spec.get("convention")
    if convention not in CONVENTIONS:
        raise manifest.error("poses.convention", f"must be one of {', '.join(CONVENTIONS)} "
                                                 "(never guessed)")
    pose_path = source / spec["file"]
    kind = spec.get("format", "tum")
    out = []
    if kind == "kitti":
        matrices = kitti_pose_rows(pose_path)
        if len(matrices) != len(images):
            raise SourceError(f"{pose_path}: {len(matrices)} pose rows for {len(images)} images "
                              "(KITTI rows pair with the images in name order)")
        if "times" in spec:
            times = read_numeric(source / spec["times"], 1)[:, 0]
            if len(times) != len(images):
                raise SourceError(f"{source / spec['times']}: {len(times)} times for "
                                  f"{len(images)} images")
        else:
            rate = float(spec.get("rate_hz", 10.0))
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


def load(source: Path, tolerance: float | None = None,
         session_id: str | None = None) -> ImportedDataset:
    manifest = _Manifest(source)
    warnings: list[str] = []
    drops: list[tuple[str, str]] = []
    camera_file = manifest.get("camera", str)
    if camera_file is None:
        raise manifest.error("camera", "needs a camera file (JSON or OpenCV YAML)")
    camera = read_camera_file(source / camera_file)
    image_dir = source / manifest.get("images", str, "images")
    if not image_dir.is_dir():
        raise manifest.error("images", f"{image_dir} is not a folder")
    images = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise SourceError(f"{image_dir}: no JPEG or PNG images")
    tolerance = float(manifest.get("tolerance_s", (int, float), 0.02)
                      if tolerance is None else tolerance)
    posed = _poses(source, manifest, images, tolerance, drops, warnings)
    depth = manifest.get("depth", dict)
    if depth is not None:
        encoding = depth.get("encoding")
        if encoding not in ("npy", "png16"):
            raise manifest.error("depth.encoding", "must be 'npy' (float metres) or 'png16'")
        if encoding == "png16" and not isinstance(depth.get("unit_m"), (int, float)):
            raise manifest.error("depth.unit_m", "png16 depth needs its unit in metres")
        depth_dir = source / depth.get("folder", "depth")
    fixes = None
    if manifest.get("gnss", str) is not None:
        try:
            fixes = read_fixes(source / manifest.data["gnss"])
        except GnssReadError as exc:
            raise SourceError(str(exc)) from None
    meta = manifest.get("session", dict, {})
    try:
        session = Session(session_id=safe_id(session_id or meta.get("id") or source.name),
                          name=str(meta.get("name", source.name)),
                          sensor=str(meta.get("sensor", "")), source=str(source),
                          time_system=str(meta.get("time_system", "unknown")))
    except FormatError as exc:
        raise manifest.error("session", str(exc)) from None

    def frames() -> Iterator[ImportedFrame]:
        for image, seconds, T in posed:
            loader = None
            if depth is not None:
                suffix = ".npy" if depth["encoding"] == "npy" else ".png"
                loader = _depth_loader(depth_dir / f"{image.stem}{suffix}", depth["encoding"],
                                       float(depth.get("unit_m", 1.0)), camera)
            yield ImportedFrame(name=safe_id(f"{session.session_id}-{image.stem}"),
                                timestamp_ns=seconds_to_ns(seconds, "frame time"),
                                T_world_cam=T, image_path=image, depth_points=loader)

    return ImportedDataset(format="generic", metric_scale=True,
                           cameras=[camera], session=session, frames=frames(),
                           frame_count=len(posed), time_system=session.time_system, drops=drops,
                           warnings=warnings, datum=_datum(manifest), fixes=fixes,
                           parameters={"tolerance_s": tolerance,
                                       "poses": manifest.data["poses"]})
