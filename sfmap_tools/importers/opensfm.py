"""OpenSfM / OpenDroneMap ``reconstruction.json`` (``sfmap build --format opensfm``).

The file is a list of reconstructions, each with ``cameras`` (by name) and ``shots`` (by
image name: ``rotation`` as an axis-angle vector and ``translation``, world-to-camera,
``x_cam = R x_world + t``). With ``reference_lla.json`` (or a reconstruction's
``reference_lla``) the world is OpenSfM's topocentric frame, East-North-Up at that point:
the map's datum, metric. Without it the world is arbitrary (scale unknown; a datum must be
chosen). Shots of every reconstruction are imported (one session); several reconstructions
without a reference are not aligned with each other, which a warning says.

Cameras: OpenSfM's normalised image coordinates are centred on the image and divided by
``max(width, height)``, with pixel centres at half-integers; sfmap's principal point is then
``width / 2 - 0.5`` (+ ``c_x * max(w, h)``). ``perspective`` (focal, k1, k2) becomes
``RADIAL``, ``simple_radial`` / ``radial`` their COLMAP namesakes, ``brown`` ``FULL_OPENCV``,
``fisheye`` ``OPENCV_FISHEYE`` (k3 = k4 = 0); ``spherical`` / ``equirectangular`` and
``dual`` are refused per camera, their shots counted as dropped. Depth is sparse: the 3-D
points each shot observes in ``tracks.csv``; without that file (a reconstruction.json copied
alone), the reconstruction's points each shot sees
(:func:`sfmap_tools.depth.visibility.visible_points`), with a warning. Times: the shots'
``capture_time`` when every shot has one, else name order at 10 Hz. Images are in
``images/``, already the displayed (EXIF-oriented) pixels OpenSfM reconstructed.
"""

from __future__ import annotations

import functools
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from sfmap_format import Camera, Datum, FormatError, Session

from ..common.textio import leaves_folder, listed_file, safe_id
from ..common.timeconv import seconds_to_ns
from ..depth.visibility import points_in_front, visible_points
from .base import ImportedDataset, ImportedFrame, SourceError
from .jsonfields import json_number, read_json, source_camera

__all__ = ["Options", "detect", "load"]

REFUSED_MODELS = ("spherical", "equirectangular", "dual")


@dataclass(frozen=True)
class Options:
    """What the OpenSfM importer takes besides the folder."""

    #: the images' folder (default: ``images`` in the source)
    images: Path | None = None
    #: the session's id (default: the folder name)
    session_id: str | None = None


def detect(source: Path) -> bool:
    return (source / "reconstruction.json").is_file()


def sfmap_camera(name: str, values: dict[str, Any], camera_id: str) -> Camera:
    """The sfmap camera of an OpenSfM one (see the module docstring)."""
    where = f"camera {name!r}"
    kind = values.get("projection_type", "perspective")
    if kind in REFUSED_MODELS:
        raise SourceError(f"{where}: projection {kind} is not one sfmap stores")
    width = int(json_number(values, "width", where))
    height = int(json_number(values, "height", where))
    size = max(width, height)
    cx = width / 2 - 0.5 + size * json_number(values, "c_x", where, 0.0)
    cy = height / 2 - 0.5 + size * json_number(values, "c_y", where, 0.0)
    k1, k2 = json_number(values, "k1", where, 0.0), json_number(values, "k2", where, 0.0)
    params: tuple[float, ...]
    if kind == "brown":
        fx = size * json_number(values, "focal_x", where)
        fy = size * json_number(values, "focal_y", where, fx / size)
        p1, p2 = json_number(values, "p1", where, 0.0), json_number(values, "p2", where, 0.0)
        k3 = json_number(values, "k3", where, 0.0)
        model, params = "FULL_OPENCV", (fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0)
    else:
        f = size * json_number(values, "focal", where)
        if kind == "fisheye":
            model, params = "OPENCV_FISHEYE", (f, f, cx, cy, k1, k2, 0.0, 0.0)
        elif kind in ("perspective", "radial"):
            model, params = "RADIAL", (f, cx, cy, k1, k2)
        elif kind == "simple_radial":
            model, params = "SIMPLE_RADIAL", (f, cx, cy, k1)
        else:
            raise SourceError(f"{where}: projection {kind} is not one sfmap stores")
    return source_camera(where, camera_id, model, width, height, params)


def _reference(source: Path, reconstructions: list[Any]) -> Datum | None:
    path = source / "reference_lla.json"
    reference = read_json(path) if path.is_file() else next(
        (r.get("reference_lla") for r in reconstructions if r.get("reference_lla")), None)
    if reference is None:
        return None
    where = f"{path.name if path.is_file() else 'reference_lla'}"
    try:
        return Datum(origin_lat_deg=json_number(reference, "latitude", where),
                     origin_lon_deg=json_number(reference, "longitude", where),
                     origin_height_m=json_number(reference, "altitude", where, 0.0))
    except FormatError as exc:
        raise SourceError(f"{where}: {exc}") from None


def _tracks(path: Path) -> dict[str, list[str]] | None:
    """Point ids (track ids) each image observes, from ``tracks.csv`` (None without it)."""
    if not path.is_file():
        return None
    observed: dict[str, list[str]] = defaultdict(list)
    with open(path, encoding="utf-8", errors="replace") as handle:
        for line in handle:
            fields = line.rstrip("\n").split("\t")
            if len(fields) >= 2 and not line.startswith("OPENSFM"):
                observed[fields[0]].append(fields[1])
    return observed


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    data = read_json(source / "reconstruction.json")
    if not isinstance(data, list) or not all(isinstance(r, dict) for r in data):
        raise SourceError(f"{source / 'reconstruction.json'}: not a list of reconstructions")
    datum = _reference(source, data)
    images = options.images or source / "images"
    warnings: list[str] = []
    if len(data) > 1 and datum is None:
        warnings.append(f"{len(data)} reconstructions without a reference_lla: their frames "
                        "are not aligned with each other")
    cameras: dict[str, Camera] = {}
    refused: dict[str, str] = {}
    drops: list[tuple[str, str]] = []
    shots: list[tuple[str, dict[str, Any], dict[str, Any]]] = []
    for reconstruction in data:
        for name, values in (reconstruction.get("cameras") or {}).items():
            if name in cameras or name in refused:
                continue
            try:
                cameras[name] = sfmap_camera(name, values, f"cam{len(cameras)}")
            except SourceError as exc:
                refused[name] = str(exc)
        points = reconstruction.get("points") or {}
        for image, shot in (reconstruction.get("shots") or {}).items():
            camera = shot.get("camera") if isinstance(shot, dict) else None
            if camera in refused:
                drops.append((image, refused[camera]))
            elif camera not in cameras:
                drops.append((image, f"camera {camera!r} is not in the reconstruction"))
            elif leaves_folder(image) or not listed_file(images / image):
                drops.append((image, f"no image {image} in {images}"))
            else:
                shots.append((image, shot, points))
    if not shots:
        raise SourceError(f"{source}: no shot with a usable camera and image ({len(drops)} "
                          f"dropped, e.g. {drops[0][1] if drops else 'none'})")
    shots.sort(key=lambda s: s[0])
    times = [s[1].get("capture_time") for s in shots]
    timed = all(isinstance(t, (int, float)) and t > 0 for t in times)
    if not timed:
        warnings.append("the shots have no capture times: frames are timed by name order at "
                        "10 Hz")
    observed = _tracks(source / "tracks.csv")
    # without tracks, each reconstruction's points as one cloud, read once
    clouds = {} if observed is not None else {
        id(points): _coordinates(points.values()) for _, _, points in shots}
    if observed is None and any(s[2] for s in shots):
        warnings.append(f"{source}: no tracks.csv: each shot's depth is the reconstruction's "
                        "points it sees (in front, inside the image, not behind a nearer "
                        "point), not the points it observed")
    session = Session(session_id=safe_id(options.session_id or source.name), name=source.name,
                      sensor=f"OpenSfM reconstruction ({len(cameras)} camera(s))",
                      source=str(source), time_system="UTC" if timed else "unknown")
    used = sorted({cameras[s[1]["camera"]].camera_id for s in shots})

    def shot_depth(image: str, points: dict[str, Any], T: np.ndarray, camera: Camera) -> Any:
        if observed is not None:
            return _sparse_depth(points, observed.get(image, []), T)
        cloud = clouds[id(points)]
        return functools.partial(visible_points, cloud, T, camera) if len(cloud) else None

    def frames() -> Iterator[ImportedFrame]:
        for k, (image, shot, points) in enumerate(shots):
            T = _pose(shot, image)
            stamp = seconds_to_ns(float(shot["capture_time"]), f"{image}: capture_time") \
                if timed else k * 100_000_000
            yield ImportedFrame(name=safe_id(Path(image).stem), timestamp_ns=stamp,
                                T_world_cam=T, image_path=images / image,
                                camera_id=cameras[shot["camera"]].camera_id, oriented=True,
                                depth_points=shot_depth(image, points, T,
                                                        cameras[shot["camera"]]))

    return ImportedDataset(format="opensfm", cameras=[c for c in cameras.values()
                                                      if c.camera_id in used],
                           session=session, frames=frames(), frame_count=len(shots),
                           drops=drops, warnings=warnings, datum=datum,
                           metric_scale=datum is not None, sparse_depth=True,
                           time_system=session.time_system,
                           parameters={"reconstructions": len(data), "images": str(images)})


def _pose(shot: dict[str, Any], image: str) -> np.ndarray:
    try:
        rotation = np.asarray(shot["rotation"], np.float64)
        translation = np.asarray(shot["translation"], np.float64)
    except (KeyError, TypeError, ValueError):
        raise SourceError(f"shot {image}: rotation and translation must be 3 numbers") from None
    if rotation.shape != (3,) or translation.shape != (3,) or \
            not np.isfinite(rotation).all() or not np.isfinite(translation).all():
        raise SourceError(f"shot {image}: rotation and translation must be 3 numbers")
    R = Rotation.from_rotvec(rotation).as_matrix()  # world-to-camera
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, -R.T @ translation
    return T


def _sparse_depth(points: dict[str, Any], ids: list[str], T_world_cam: np.ndarray) -> Any:
    """The shot's observed points in its camera frame (None without any)."""
    def load_points() -> np.ndarray | None:
        xyz = _coordinates(points[i] for i in ids if i in points)
        if not len(xyz):
            return None
        return points_in_front(xyz, T_world_cam)

    return load_points if ids else None


def _coordinates(records: Any) -> np.ndarray:
    """The finite ``coordinates`` (3 numbers) of point records (M, 3); others are skipped."""
    xyz = []
    for record in records:
        value = record.get("coordinates") if isinstance(record, dict) else None
        if isinstance(value, list) and len(value) == 3 and \
                all(isinstance(v, (int, float)) for v in value):
            xyz.append(value)
    found = np.asarray(xyz, np.float64).reshape(-1, 3)
    return found[np.isfinite(found).all(axis=1)]
