"""COLMAP sparse model: ``cameras``, ``images``, ``points3D`` (``.bin`` or ``.txt``) in SRC,
``SRC/sparse`` or ``SRC/sparse/0``; images in ``--images DIR`` (default ``SRC/images`` or the
``images`` folder beside ``sparse``).

Convention: COLMAP stores world-to-camera (``qw qx qy qz tx ty tz``, ``X_cam = R X_world + t``),
so poses are inverted. COLMAP puts pixel centres at half-integers: principal points move by
-0.5 px to sfmap's integer-centre convention. Depth is sparse: the model's 3-D points observed
in each image, moved into that camera and reduced to the grid like any depth (invalid where no
point falls). A COLMAP world has no datum and no time: geo-reference it (``--georef`` with
``--exif`` or ``--gnss``, or ``--local``); frames are timed by their photos' EXIF capture
time when every photo has one, else by name order at 10 Hz (warned).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sfmap_format import Camera, FormatError, Session
from sfmap_format.model import CAMERA_MODELS, SINGLE_FOCAL_MODELS
from sfmap_format.pose import quat_wxyz_to_matrix

from ..common.imageio import exif_capture_time
from ..common.textio import leaves_folder, safe_id
from .base import ImportedDataset, ImportedFrame, SourceError
from .colmap_model import ColmapCamera, ColmapImage, ColmapModel, find_model, read_model

__all__ = ["detect", "load", "sfmap_camera"]



def detect(source: Path) -> bool:
    return find_model(source) is not None


def sfmap_camera(camera: ColmapCamera) -> Camera:
    """The sfmap camera of a COLMAP one (principal point moved by -0.5 px)."""
    if camera.model not in CAMERA_MODELS:
        raise SourceError(f"camera model {camera.model} is not one sfmap stores (spec CAM-1: "
                          f"{', '.join(CAMERA_MODELS)})")
    params = list(camera.params)
    c = 1 if camera.model in SINGLE_FOCAL_MODELS else 2
    params[c] -= 0.5
    params[c + 1] -= 0.5
    try:
        return Camera(camera_id=f"cam{camera.camera_id}", model=camera.model,
                      width=camera.width, height=camera.height, params=tuple(params))
    except FormatError as exc:
        raise SourceError(f"COLMAP camera {camera.camera_id}: {exc}") from None


def _image_folder(source: Path, model_folder: Path, images: Path | None) -> Path:
    if images is not None:
        if not images.is_dir():
            raise SourceError(f"{images}: image folder not found")
        return images
    for candidate in (source / "images", model_folder.parent / "images",
                      model_folder.parent.parent / "images"):
        if candidate.is_dir():
            return candidate
    raise SourceError(f"{source}: no images folder beside the model; pass --images DIR")


@dataclass(frozen=True)
class Options:
    """What the colmap importer takes besides the folder (``sfmap build --format colmap``)."""

    #: the folder the model's image names are relative to (default: found beside the model)
    images: Path | None = None
    #: the session's id (default: the folder name)
    session_id: str | None = None


def load(source: Path, options: Options = Options()) -> ImportedDataset:
    images, session_id = options.images, options.session_id
    found = find_model(source)
    if found is None:
        raise SourceError(f"{source}: no COLMAP model (cameras, images, points3D .bin/.txt)")
    model_folder, ext = found
    model = read_model(model_folder, ext)
    image_dir = _image_folder(source, model_folder, images)
    cameras, refused = {}, {}
    for cid, colmap_camera in model.cameras.items():
        try:
            cameras[cid] = sfmap_camera(colmap_camera)
        except SourceError as exc:  # one camera sfmap cannot store drops its frames only
            refused[cid] = str(exc)
    drops: list[tuple[str, str]] = []
    selected = []
    for image in model.images:
        if image.camera_id in refused:
            drops.append((image.name, refused[image.camera_id]))
        elif image.camera_id not in cameras:
            drops.append((image.name, f"camera {image.camera_id} not in cameras{ext}"))
        elif leaves_folder(image.name):
            drops.append((image.name, "its name points outside the images folder"))
        else:
            selected.append(image)
    used = sorted({image.camera_id for image in selected})
    times, time_system, warnings = _capture_times(source, [image_dir / i.name for i in selected])
    session = Session(session_id=safe_id(session_id or source.name), name=source.name,
                      sensor=f"COLMAP model ({len(used)} camera(s))", source=str(source),
                      time_system=time_system)

    def frames() -> Iterator[ImportedFrame]:
        for index, image in enumerate(selected):
            R = quat_wxyz_to_matrix(image.q_cam_world / np.linalg.norm(image.q_cam_world))
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R.T, -R.T @ image.t_cam_world
            yield ImportedFrame(name=safe_id(str(Path(image.name).with_suffix(""))),
                                timestamp_ns=times[index], T_world_cam=T,
                                image_path=image_dir / image.name,
                                depth_points=_sparse_depth(model, image, R),
                                camera_id=cameras[image.camera_id].camera_id)

    return ImportedDataset(format="colmap", sparse_depth=True,
                           cameras=[cameras[c] for c in used], session=session,
                           frames=frames(), frame_count=len(selected), drops=drops,
                           warnings=warnings, time_system=time_system,
                           parameters={"model": str(model_folder), "encoding": ext,
                                       "images": str(image_dir),
                                       "points3d": len(model.point_ids)})


def _capture_times(source: Path, paths: list[Path]) -> tuple[list[int], str, list[str]]:
    """Each image's capture time from its EXIF when every image has one (UTC when they all
    state their offset, else the camera's clock, time system unknown); else name order at
    10 Hz, with the warning saying why."""
    found = [exif_capture_time(path) for path in paths]
    if paths and all(found):
        utc = all(is_utc for _, is_utc in found)  # type: ignore[misc]
        times = [ns for ns, _ in found]  # type: ignore[misc]
        return times, "UTC" if utc else "unknown", [] if utc else [
            f"{source}: frames timed by their EXIF capture time, the camera's clock (the photos "
            "state no UTC offset: time system unknown)"]
    missing = sum(not f for f in found)
    why = (f"{missing} of {len(paths)} images have no EXIF capture time" if any(found)
           else "COLMAP models carry no time and the images no EXIF capture time")
    return [k * 100_000_000 for k in range(len(paths))], "unknown", [
        f"{source}: {why}; frames are timed by name order at 10 Hz (time system unknown)"]


def _sparse_depth(model: ColmapModel, image: ColmapImage, R: np.ndarray):
    def load_points() -> np.ndarray:
        world = model.points(image.point3d_ids)
        return world @ R.T + image.t_cam_world
    return load_points
