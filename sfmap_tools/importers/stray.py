"""Stray Scanner's capture folder (``sfmap build --format stray``).

The iPhone app writes ``camera_matrix.csv`` (the 3x3 intrinsics of the colour video),
``odometry.csv`` (header ``timestamp, frame, x, y, z, qx, qy, qz, qw``, one row per video
frame), ``rgb.mp4``, ``depth/NNNNNN.png`` (16-bit millimetres, 256x192) and
``confidence/NNNNNN.png`` (ARKit confidence 0 / 1 / 2); ``imu.csv`` is not needed. Conventions,
checked on the sample in ``../shared/data/formats/rgbd_phone_capture/stray_scanner``: poses are
camera-to-world with OpenCV camera axes (unlike Record3D's), in ARKit's world (+Y up,
metres); ``frame`` numbers the video's frames and the depth files; timestamps are seconds of
the phone's clock (time system unknown); ``camera_matrix.csv`` is for ARKit's 1920x1440 captured
image, scaled to colour frames of another size (same aspect ratio). Colour comes from an
``rgb/`` folder of frames named by that number (``000000.jpg``: ``ffmpeg -i rgb.mp4
-start_number 0 rgb/%06d.jpg``) when there is one, else from ``rgb.mp4`` decoded in order
(each frame re-encoded once at the map's JPEG quality); rows without a colour frame are
dropped with that reason.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sfmap_format import Camera, Session

from ..common.imageio import image_header
from ..common.poses import checked_pose
from ..common.textio import read_table, safe_id
from ..common.timeconv import seconds_to_ns
from ..depth.grids import read_depth_image
from .arkit import ARKIT_UP, ARKIT_UP_SOURCE, DEFAULT_MIN_CONFIDENCE, confident_points
from .base import DepthPoints, ImportedDataset, ImportedFrame, SourceError
from .jsonfields import source_camera

__all__ = ["Options", "detect", "load"]

#: The size of ARKit's captured image, which ``camera_matrix.csv`` describes.
CAPTURE_SIZE = (1920, 1440)
#: Quality of the intermediate JPEG a video frame travels as (the build re-encodes it).
VIDEO_FRAME_QUALITY = 95


@dataclass(frozen=True)
class Options:
    """What the Stray Scanner importer takes besides the folder."""

    #: depth cells below this ARKit confidence (0 low, 1 medium, 2 high) are invalid
    min_confidence: int = DEFAULT_MIN_CONFIDENCE
    #: the session's id (default: the folder name)
    session_id: str | None = None


def detect(source: Path) -> bool:
    return (source / "odometry.csv").is_file() and (source / "camera_matrix.csv").is_file()


@dataclass(frozen=True)
class _Row:
    frame: int
    time_ns: int
    T_world_cam: np.ndarray


def _rows(path: Path, drops: list[tuple[str, str]]) -> list[_Row]:
    rows = []
    for number, fields in read_table(path, ","):
        if fields and fields[0].lower() == "timestamp":
            continue
        where = f"{path.name}:{number}"
        if len(fields) != 9:
            raise SourceError(f"{where}: expected timestamp, frame, x, y, z, qx, qy, qz, qw")
        try:
            frame = int(fields[1])
            time_ns = seconds_to_ns(fields[0], f"{where}: timestamp")
            t = np.array(fields[2:5], float)
            q = np.array([fields[8], *fields[5:8]], float)
        except ValueError as exc:
            raise SourceError(f"{where}: {exc}") from None
        try:
            rows.append(_Row(frame, time_ns, checked_pose(t, q)))
        except ValueError as exc:
            drops.append((f"{frame:06d}", str(exc)))
    if not rows:
        raise SourceError(f"{path}: no poses")
    return rows


def _frame_size(source: Path, rows: list[_Row]) -> tuple[int, int] | None:
    """Width and height of the first ``rgb/`` frame of an odometry row, if any."""
    for row in rows:
        for suffix in (".jpg", ".png"):
            width, height, _ = image_header(source / "rgb" / f"{row.frame:06d}{suffix}")
            if width:
                return width, height
    return None


def _video_size(video: Path) -> tuple[int, int, int]:
    """Width, height and frame count of the video (zeros when OpenCV cannot open it)."""
    capture = cv2.VideoCapture(str(video))
    try:
        size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
                int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                int(capture.get(cv2.CAP_PROP_FRAME_COUNT)))
        return size if capture.isOpened() and min(size[:2]) > 0 else (0, 0, 0)
    finally:
        capture.release()


def _camera(source: Path, frames: tuple[int, int]) -> Camera:
    """The colour camera: ``camera_matrix.csv`` is for ARKit's captured image
    (:data:`CAPTURE_SIZE`) when its principal point is that image's centre, else for the
    frames; frames of another size with the same aspect ratio scale it."""
    path = source / "camera_matrix.csv"
    rows = [row for _, row in read_table(path, ",")]
    try:
        K = np.array([[float(v) for v in row] for row in rows])
    except ValueError:
        raise SourceError(f"{path}: not a table of numbers") from None
    if K.shape != (3, 3):
        raise SourceError(f"{path}: expected a 3x3 matrix")
    centred = all(abs(2 * K[axis, 2] / CAPTURE_SIZE[axis] - 1) < 0.05 for axis in (0, 1))
    size = CAPTURE_SIZE if centred else frames
    camera = source_camera(path.name, "cam0", "PINHOLE", size[0], size[1],
                           (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    if frames != size:
        if abs(frames[0] * size[1] - frames[1] * size[0]) > 0.01 * size[0] * size[1]:
            raise SourceError(f"{source}: colour frames are {frames[0]}x{frames[1]}, "
                              f"{path.name} is for {size[0]}x{size[1]} (another aspect ratio)")
        camera = camera.resized(*frames)
    return camera


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    drops: list[tuple[str, str]] = []
    rows = _rows(source / "odometry.csv", drops)
    folder, video = source / "rgb", source / "rgb.mp4"
    width, height, count = _video_size(video) if video.is_file() else (0, 0, 0)
    frame_size = _frame_size(source, rows) if folder.is_dir() else None
    if frame_size is None and not width:
        raise SourceError(f"{source}: no colour frames (an rgb.mp4 OpenCV decodes, or an "
                          "rgb/ folder of frames named like 000000.jpg)")
    camera = _camera(source, frame_size or (width, height))
    if frame_size is not None:
        found = []
        for row in rows:
            image = next((p for p in (folder / f"{row.frame:06d}.jpg",
                                      folder / f"{row.frame:06d}.png") if p.is_file()), None)
            if image is None:
                drops.append((f"{row.frame:06d}", "no colour frame in rgb/ (NNNNNN.jpg)"))
            else:
                found.append((row, image))
    else:
        if count <= 0:
            raise SourceError(f"{video}: OpenCV reads no frame count from the video; extract "
                              "its frames into rgb/ (ffmpeg -i rgb.mp4 -start_number 0 "
                              "rgb/%06d.jpg)")
        found = [(row, video) for row in rows if row.frame < count]
        drops += [(f"{row.frame:06d}", f"rgb.mp4 has {count} frames, none for this row")
                  for row in rows if row.frame >= count]
    session = Session(session_id=options.session_id or safe_id(source.name), name=source.name,
                      sensor="Stray Scanner (iPhone LiDAR, ARKit poses)", source=str(source),
                      time_system="unknown")

    def frame(row: _Row, image: Path, jpeg: bytes | None = None) -> ImportedFrame:
        return ImportedFrame(name=f"{row.frame:06d}", timestamp_ns=row.time_ns,
                             T_world_cam=row.T_world_cam, image_path=image, image_jpeg=jpeg,
                             keep_jpeg=jpeg is None,
                             depth_points=_depth_loader(source, row.frame, camera,
                                                        options.min_confidence))

    def from_folder() -> Iterator[ImportedFrame]:
        for row, image in found:
            yield frame(row, image)

    def from_video() -> Iterator[ImportedFrame]:
        by_frame = {row.frame: row for row, _ in found}
        capture = cv2.VideoCapture(str(video))
        try:
            for index in range(max(by_frame) + 1):
                ok, pixels = capture.read()
                if not ok:
                    raise SourceError(f"{video}: decoding stopped at frame {index} of the "
                                      f"{count} its header declares")
                if index in by_frame:
                    _, data = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY,
                                                                  VIDEO_FRAME_QUALITY])
                    yield frame(by_frame[index], video, data.tobytes())
        finally:
            capture.release()

    return ImportedDataset(format="stray", cameras=[camera], session=session,
                           frames=from_folder() if frame_size else from_video(),
                           frame_count=len(found),
                           drops=drops, metric_scale=True, up=ARKIT_UP,
                           up_source=ARKIT_UP_SOURCE,
                           parameters={"min_confidence": options.min_confidence,
                                       "colour": "rgb/" if frame_size else "rgb.mp4"})


def _depth_loader(source: Path, frame: int, camera: Camera, min_confidence: int
                  ) -> DepthPoints | None:
    """The frame's LiDAR depth; None when the capture has no depth file for it (the app
    writes one per frame; thinned copies keep some)."""
    path = source / "depth" / f"{frame:06d}.png"
    if not path.is_file():
        return None

    def load_points() -> np.ndarray:
        depth = read_depth_image(path, "png16", 1e-3)
        confidence = source / "confidence" / f"{frame:06d}.png"
        return confident_points(depth, camera, confidence if confidence.is_file() else None,
                                min_confidence)

    return load_points
