"""Agisoft Metashape camera export, ``cameras.xml`` (``sfmap build --format metashape``).

File > Export Cameras > Agisoft XML writes one ``<document>`` with a ``<chunk>`` of
``<sensors>`` (resolution and a ``<calibration>``: ``f`` in pixels, ``cx cy`` offsets from the
image centre, ``b1`` affinity, ``b2`` skew, ``k1..k4``, ``p1..p4``) and ``<cameras>`` (``label``
= the photo's file name without extension, ``sensor_id``, a row-major 4x4 camera-to-chunk
``<transform>`` once aligned). Conventions (Metashape's manual, appendix "Camera models", and
the samples in ``../shared/data/formats/metashape_xml``): camera axes as OpenCV's (x right,
y down, looking along +z); a pixel ``u = w / 2 + cx + x'(f + b1) + y' b2``, ``v = h / 2 + cy +
y' f`` with the top-left pixel's centre at (0.5, 0.5), moved by -0.5 px to sfmap's integer
centres; Metashape's tangential terms are OpenCV's swapped (Metashape ``p1`` is OpenCV's ``p2``);
the calibration describes the photo as stored (its EXIF orientation, also in
``<orientation>``, is applied by the build's orientation rule). ``frame`` sensors become
FULL_OPENCV, ``fisheye`` ones OPENCV_FISHEYE; ``spherical`` / ``cylindrical`` sensors and
calibrations with ``k4`` (frame), ``p3`` or ``p4`` are refused per sensor (their cameras
counted); a skew ``b2`` has no place in the format's models and is dropped with a warning
that says how many pixels that moves the image corners. Cameras without a transform (not
aligned) are dropped with that reason. A chunk ``<transform>`` (rotation, translation,
scale) of a chunk in a local coordinate system is applied, and its ``scale`` makes the world
metric (else the scale is unknown); geo-referenced chunks (a geocentric world) are refused.
Photos are found by label under the source (or ``--images``); photos downscaled from the
calibrated size (same aspect ratio) scale the intrinsics, warned. No capture times: frames
are timed by label order at 10 Hz.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from sfmap_format import Camera, FormatError, Session
from sfmap_format.pose import is_rotation_matrix

from ..common.imageio import image_header
from ..common.textio import images_under, safe_id
from .base import ImportedDataset, ImportedFrame, SourceError

__all__ = ["Options", "detect", "load"]

#: XML files larger than this are refused before parsing.
MAX_XML_BYTES = 256 << 20
_REFUSED_TERMS = {"frame": ("k4", "p3", "p4"), "fisheye": ("p1", "p2", "p3", "p4")}


@dataclass(frozen=True)
class Options:
    """What the Metashape importer takes besides the folder."""

    #: the folder of the photos (default: found by label under the source)
    images: Path | None = None
    #: the XML file's name in the folder
    xml: str = "cameras.xml"
    #: the session's id (default: the folder name)
    session_id: str | None = None


def detect(source: Path) -> bool:
    path = source / "cameras.xml"
    if not path.is_file():
        return False
    with open(path, "rb") as handle:
        head = handle.read(4096)
    return b"<document" in head and b"<chunk" in head


def _parse(path: Path) -> ElementTree.Element:
    if not path.is_file():
        raise SourceError(f"{path}: no such file")
    if path.stat().st_size > MAX_XML_BYTES:
        raise SourceError(f"{path}: larger than {MAX_XML_BYTES >> 20} MB")
    try:
        return ElementTree.parse(path).getroot()  # expat: no external entities, bounded expansion
    except ElementTree.ParseError as exc:
        raise SourceError(f"{path}: not XML ({exc})") from None


def _number(element: ElementTree.Element | None, name: str, where: str,
            default: float = 0.0) -> float:
    found = None if element is None else element.find(name)
    if found is None or found.text is None:
        return default
    try:
        value = float(found.text)
    except ValueError:
        raise SourceError(f"{where}: <{name}> {found.text!r} is not a number") from None
    if not np.isfinite(value):
        raise SourceError(f"{where}: <{name}> is not finite")
    return value


def _size(element: ElementTree.Element | None, where: str) -> tuple[int, int]:
    resolution = None if element is None else element.find("resolution")
    try:
        width, height = int(resolution.get("width", "")), int(resolution.get("height", ""))
    except (AttributeError, ValueError):
        raise SourceError(f"{where}: no <resolution width= height=>") from None
    if width <= 0 or height <= 0:
        raise SourceError(f"{where}: resolution {width}x{height}")
    return width, height


def sfmap_camera(sensor: ElementTree.Element, camera_id: str) -> tuple[Camera, float]:
    """The sfmap camera of a Metashape sensor (see the module docstring) and the skew ``b2``
    it leaves out (pixels)."""
    where = f"sensor {sensor.get('id')} ({sensor.get('label', '')})"
    kind = sensor.get("type", "frame")
    if kind not in _REFUSED_TERMS:
        raise SourceError(f"{where}: {kind} sensors have no model in the format")
    calibration = sensor.find("calibration")
    if calibration is None:
        raise SourceError(f"{where}: no calibration")
    width, height = _size(calibration if calibration.find("resolution") is not None
                          else sensor, where)
    value = {name: _number(calibration, name, where)
             for name in ("f", "cx", "cy", "b1", "b2", "k1", "k2", "k3", "k4",
                          "p1", "p2", "p3", "p4")}
    if value["f"] <= 0:
        raise SourceError(f"{where}: no focal length f")
    unrepresented = [name for name in _REFUSED_TERMS[kind] if value[name] != 0.0]
    if unrepresented:
        raise SourceError(f"{where}: the {', '.join(unrepresented)} terms of a {kind} "
                          "calibration have no place in the format's models")
    fx, fy = value["f"] + value["b1"], value["f"]
    cx, cy = width / 2 + value["cx"] - 0.5, height / 2 + value["cy"] - 0.5
    try:
        if kind == "fisheye":
            camera = Camera(camera_id=camera_id, model="OPENCV_FISHEYE", width=width,
                            height=height, params=(fx, fy, cx, cy, value["k1"], value["k2"],
                                                   value["k3"], value["k4"]))
        else:
            camera = Camera(camera_id=camera_id, model="FULL_OPENCV", width=width,
                            height=height,
                            params=(fx, fy, cx, cy, value["k1"], value["k2"], value["p2"],
                                    value["p1"], value["k3"], 0.0, 0.0, 0.0))
    except FormatError as exc:
        raise SourceError(f"{where}: {exc}") from None
    return camera, value["b2"]


def _numbers(text: str | None, count: int, where: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in (text or "").split()])
    except ValueError:
        raise SourceError(f"{where}: not {count} numbers") from None
    if values.shape != (count,) or not np.isfinite(values).all():
        raise SourceError(f"{where}: not {count} finite numbers")
    return values


def _chunk_transform(chunk: ElementTree.Element, where: str) -> tuple[np.ndarray, bool]:
    """Chunk-to-world (4x4 with the scale in its rotation block) and whether the chunk states
    a scale; a chunk referenced to a geographic or projected system is refused (its world
    is geocentric, which this importer does not convert)."""
    element = chunk.find("transform")
    if element is None:
        return np.eye(4), False
    reference = (chunk.findtext("reference") or "").strip()
    if reference and not reference.startswith("LOCAL_CS"):
        raise SourceError(f"{where}: the chunk is geo-referenced ({reference[:60]}...); "
                          "export the cameras in a local coordinate system and geo-reference "
                          "with sfmap (--gnss, --exif)")
    rotation, translation = element.find("rotation"), element.find("translation")
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = _numbers(rotation.text, 9, f"{where} rotation").reshape(3, 3)
    if translation is not None:
        T[:3, 3] = _numbers(translation.text, 3, f"{where} translation")
    T[:3, :3] *= _number(element, "scale", where, 1.0)
    return T, element.find("scale") is not None


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    path = source / options.xml
    root = _parse(path)
    chunk = root.find("chunk") if root.tag == "document" else None
    if chunk is None:
        raise SourceError(f"{path}: not a Metashape camera export (no <document><chunk>)")
    chunk_to_world, scaled = _chunk_transform(chunk, f"{path.name}: chunk transform")
    warnings: list[str] = []
    cameras: dict[str, Camera] = {}
    refused: dict[str, str] = {}
    for sensor in chunk.iter("sensor"):
        key = str(sensor.get("id"))
        try:
            camera, skew = sfmap_camera(sensor, safe_id(sensor.get("label") or f"sensor{key}"))
        except SourceError as exc:
            refused[key] = str(exc)
            continue
        if skew:
            corner = abs(skew) * (camera.height / 2) / camera.params[1]
            warnings.append(f"sensor {key}: its skew b2 = {skew:.3g} px is dropped (the "
                            f"format's models have none): up to {corner:.1f} px at the top "
                            "and bottom edges")
        cameras[key] = camera
    roots = [r for r in (options.images, source / "images", source)
             if r is not None and r.is_dir()]
    photos = images_under(roots, by_stem=True)
    drops: list[tuple[str, str]] = []
    views: list[tuple[str, Path, np.ndarray, str]] = []
    for element in chunk.iter("camera"):
        label = element.get("label") or str(element.get("id"))
        key = str(element.get("sensor_id"))
        transform = element.find("transform")
        if key in refused:
            drops.append((label, refused[key]))
        elif key not in cameras:
            drops.append((label, f"sensor {key} is not in {path.name}"))
        elif transform is None:
            drops.append((label, "not aligned (no transform)"))
        elif label not in photos:
            drops.append((label, "photo not found (by label, under the source)"))
        else:
            try:
                T = chunk_to_world @ _numbers(transform.text, 16,
                                              f"camera {label} transform").reshape(4, 4)
                scale = np.cbrt(np.linalg.det(T[:3, :3]))
                T[:3, :3] /= scale
                if not is_rotation_matrix(T[:3, :3], 1e-5):
                    raise SourceError(f"camera {label}: the transform is not a rotation")
            except SourceError as exc:
                drops.append((label, str(exc)))
                continue
            views.append((label, photos[label], T, key))
    if not views:
        raise SourceError(f"{path}: no aligned camera with a photo ({len(drops)} dropped, e.g. "
                          f"{drops[0][1] if drops else 'none'})")
    views.sort(key=lambda v: v[0])
    stored = _stored_cameras(cameras, views, warnings)
    session = Session(session_id=safe_id(options.session_id or source.name), name=source.name,
                      sensor="Agisoft Metashape", source=str(source), time_system="unknown")

    def frames() -> Iterator[ImportedFrame]:
        for k, (label, photo, T, key) in enumerate(views):
            yield ImportedFrame(name=safe_id(label), timestamp_ns=k * 100_000_000,
                                T_world_cam=T, image_path=photo,
                                camera_id=stored[key].camera_id)

    warnings.append(f"{path.name} has no capture times: frames are timed by label order at "
                    "10 Hz")
    used = {key for *_, key in views}
    return ImportedDataset(format="metashape",
                           cameras=[stored[key] for key in sorted(used)], session=session,
                           frames=frames(), frame_count=len(views), drops=drops,
                           warnings=warnings, metric_scale=scaled,
                           parameters={"xml": options.xml,
                                       "version": root.get("version", "")})


def _stored_cameras(cameras: dict[str, Camera], views: list[tuple[str, Path, np.ndarray, str]],
                    warnings: list[str]) -> dict[str, Camera]:
    """Each used sensor's camera at the size its photos are stored at (downscaled copies
    scale the calibration; another aspect ratio is refused)."""
    stored: dict[str, Camera] = {}
    for label, photo, _, key in views:
        if key in stored:
            continue
        camera = cameras[key]
        width, height, _ = image_header(photo)
        if (width, height) != (camera.width, camera.height) and width:
            if abs(width * camera.height - height * camera.width) > 0.01 * width * height:
                raise SourceError(f"{photo}: {width}x{height}, its sensor is calibrated for "
                                  f"{camera.width}x{camera.height} (another aspect ratio)")
            warnings.append(f"sensor {key}: photos are {width}x{height}, the calibration "
                            f"for {camera.width}x{camera.height}: scaled to the photos")
            camera = camera.resized(width, height)
        stored[key] = camera
    return stored
