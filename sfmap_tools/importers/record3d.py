"""Record3D's "EXR + JPG" export (``sfmap build --format record3d``).

The iPhone app writes ``metadata.json`` (``w h`` of the colour images, ``dw dh`` of the depth,
``K`` the 3x3 intrinsics of the colour image stored column-major, ``poses`` one ``[qx, qy, qz,
qw, tx, ty, tz]`` per frame, ``frameTimestamps`` seconds from the start, ``fps``),
``rgb/<i>.jpg``, ``depth/<i>.exr`` (one float channel, metres) and, for LiDAR captures,
``conf/<i>.png`` (ARKit confidence 0 / 1 / 2). Conventions, checked on the sample in
``../shared/data/formats/rgbd_phone_capture/record3d_exr_rgbd``: poses are camera-to-world
with OpenGL / ARKit camera axes (x right, y up, looking along -z), so the sfmap pose is
``T @ diag(1, -1, -1, 1)``; the world is ARKit's (+Y up, metres); depth is z-depth along the
view direction at ``dw x dh``, read through ``K`` scaled by ``dw / w``. Frame ``i`` is pose
``i``; poses without an image are dropped with that reason. Times are relative to the start of
the recording (time system unknown).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sfmap_format import Camera, Session

from ..common.exr import ExrError, read_exr_channel
from ..common.poses import checked_pose
from ..common.textio import safe_id
from ..common.timeconv import seconds_to_ns
from .arkit import ARKIT_UP, ARKIT_UP_SOURCE, DEFAULT_MIN_CONFIDENCE, confident_points
from .base import DepthPoints, DepthUnavailable, ImportedDataset, ImportedFrame, SourceError
from .jsonfields import json_mentions, json_number, read_json, source_camera

__all__ = ["Options", "detect", "load"]

#: OpenGL camera axes to OpenCV's: y and z flipped.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Options:
    """What the Record3D importer takes besides the folder."""

    #: depth cells below this ARKit confidence (0 low, 1 medium, 2 high) are invalid
    min_confidence: int = DEFAULT_MIN_CONFIDENCE
    #: the session's id (default: the folder name)
    session_id: str | None = None


def detect(source: Path) -> bool:
    return (source / "rgb").is_dir() and json_mentions(source / "metadata.json", "poses") \
        and json_mentions(source / "metadata.json", "dw")


def _camera(data: dict[str, Any], where: str) -> Camera:
    K = data.get("K")
    if not isinstance(K, list) or len(K) != 9 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in K):
        raise SourceError(f"{where}: K is not 9 numbers")
    width, height = int(json_number(data, "w", where)), int(json_number(data, "h", where))
    matrix = np.array(K, float).reshape(3, 3).T  # stored column-major
    return source_camera(where, "cam0", "PINHOLE", width, height,
                         (matrix[0, 0], matrix[1, 1], matrix[0, 2], matrix[1, 2]))


def _pose(values: Any, where: str) -> np.ndarray:
    if not isinstance(values, list) or len(values) != 7:
        raise SourceError(f"{where}: not [qx, qy, qz, qw, tx, ty, tz]")
    try:
        q = np.array([values[3], values[0], values[1], values[2]], float)
        t = np.array(values[4:7], float)
    except (TypeError, ValueError):
        raise SourceError(f"{where}: not numbers") from None
    try:
        return checked_pose(t, q) @ GL_TO_CV
    except ValueError as exc:
        raise SourceError(f"{where}: {exc}") from None


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    path = source / "metadata.json"
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("poses"), list):
        raise SourceError(f"{path}: not a Record3D metadata file (no poses)")
    camera = _camera(data, path.name)
    stamps = data.get("frameTimestamps")
    fps = json_number(data, "fps", path.name, 60.0)
    drops: list[tuple[str, str]] = []
    frames: list[tuple[int, Path, np.ndarray, int]] = []
    for i, values in enumerate(data["poses"]):
        image = source / "rgb" / f"{i}.jpg"
        if not image.is_file():
            drops.append((str(i), "no colour image in rgb/ (<frame>.jpg)"))
            continue
        try:
            T = _pose(values, f"{path.name}: poses[{i}]")
            seconds = stamps[i] if isinstance(stamps, list) and i < len(stamps) else i / fps
            time_ns = seconds_to_ns(seconds, f"{path.name}: frameTimestamps[{i}]")
        except (SourceError, ValueError) as exc:
            drops.append((str(i), str(exc)))
            continue
        frames.append((i, image, T, time_ns))
    if not frames:
        raise SourceError(f"{source}: no frame with an image and a pose ({len(drops)} dropped, "
                          f"e.g. {drops[0][1] if drops else 'none'})")
    session = Session(session_id=options.session_id or safe_id(source.name), name=source.name,
                      sensor="Record3D (iPhone LiDAR, ARKit poses)", source=str(source),
                      time_system="unknown")

    def imported() -> Iterator[ImportedFrame]:
        for i, image, T, time_ns in frames:
            yield ImportedFrame(name=str(i), timestamp_ns=time_ns, T_world_cam=T,
                                image_path=image,
                                depth_points=_depth_loader(source, i, camera,
                                                           options.min_confidence))

    return ImportedDataset(format="record3d", cameras=[camera], session=session,
                           frames=imported(), frame_count=len(frames), drops=drops,
                           metric_scale=True, up=ARKIT_UP, up_source=ARKIT_UP_SOURCE,
                           parameters={"min_confidence": options.min_confidence,
                                       "depth_size": [data.get("dw"), data.get("dh")]})


def _depth_loader(source: Path, i: int, camera: Camera, min_confidence: int
                  ) -> DepthPoints | None:
    """The frame's LiDAR depth; None when the export has no depth file for it."""
    path = source / "depth" / f"{i}.exr"
    if not path.is_file():
        return None

    def load_points() -> np.ndarray:
        try:
            depth = read_exr_channel(path)
        except ExrError as exc:
            raise DepthUnavailable(str(exc).removeprefix(f"{path}: "), path.name) from None
        confidence = source / "conf" / f"{i}.png"
        return confident_points(depth, camera, confidence if confidence.is_file() else None,
                                min_confidence)

    return load_points
