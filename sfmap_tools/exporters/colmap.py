"""Export a map as a COLMAP sparse model (``sfmap export MAP --to colmap -o DIR``).

``DIR/images/`` gets every frame's image as stored (``<frame id>.jpg``, ``.webp`` or
``.avif``), and ``DIR`` the model, as text (``cameras.txt``, ``images.txt``,
``points3D.txt``) or COLMAP's binary layout (``--binary``): what ``colmap gui``,
``pycolmap.Reconstruction(DIR)`` and the Gaussian-splatting and NeRF tools that start from a
COLMAP model read.

Conventions, the reverse of the importer's: cameras keep their model and parameters (the
spec's models are COLMAP's), principal points move by +0.5 px (COLMAP puts pixel centres at
half-integers); images carry the world-to-camera rotation as ``QW QX QY QZ`` and translation;
camera ids are numbered from 1 in the map's camera order, image ids in frame order.

``--undistort`` writes pinhole cameras and resampled images instead
(:mod:`.undistort`: the reference Gaussian-splatting trainer reads nothing else); the points
do not change, their observations are their projections through the pinhole cameras.

Points come from the depth grids: each valid cell is lifted through the depth camera and seen
by its frame at its pixel; cells of several frames that fall in one voxel (``voxel``, map
units; default 0.1) become one point with a track over those frames. A track's 2-D
observations are the point's projections (the depth grid measures the point, not a
keypoint), and the ``ERROR`` column is the RMS distance in pixels between them and the cells
merged, which says how well the frames' depths agree there.

What a COLMAP model cannot carry is counted in the report: descriptor sets, depth sigma,
sessions and scores, the datum (the model is in the map's ENU frame; ``datum.json`` beside
the model keeps the origin), frames without depth (their images are registered, with no
points).
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera, SfMap, open_map
from sfmap_format.codecs import encode_jpeg, image_codec
from sfmap_format.model import SINGLE_FOCAL_MODELS
from sfmap_format.pose import invert_pose, pose_parts

from ..common.errors import ToolUsageError
from ..importers.colmap_model import COLMAP_MODELS
from .cloud import DepthCells, VoxelCloud
from .folder import write_export_folder
from .undistort import Undistorter

__all__ = ["ColmapExport", "colmap_camera_params", "export_colmap", "world_to_camera"]

#: Image file extension per stored codec.
EXTENSIONS = {"jpeg": ".jpg", "webp": ".webp", "avif": ".avif"}
_MODEL_IDS = {name: model_id for model_id, (name, _) in COLMAP_MODELS.items()}


@dataclass
class ColmapExport:
    """What an export wrote and what the COLMAP model could not carry."""

    output: str
    cameras: int = 0
    images: int = 0
    points: int = 0
    observations: int = 0
    binary: bool = False
    #: Cameras written as undistorted pinholes (``--undistort``), with their images.
    undistorted: int = 0
    not_carried: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"output": self.output, "format": "colmap", "binary": self.binary,
                "cameras": self.cameras, "images": self.images, "points": self.points,
                "observations": self.observations, "undistorted": self.undistorted,
                "not_carried": self.not_carried}


def colmap_camera_params(camera: Camera) -> list[float]:
    """The camera's parameters in COLMAP's pixel convention (principal point + 0.5 px)."""
    params = list(camera.params)
    c = 1 if camera.model in SINGLE_FOCAL_MODELS else 2
    params[c] += 0.5
    params[c + 1] += 0.5
    return params


def export_colmap(source: str | os.PathLike[str], output: str | os.PathLike[str], *,
                  binary: bool = False, voxel: float = 0.1, undistort: bool = False,
                  jpeg_quality: int = 95, overwrite: bool = False,
                  progress: Callable[[int], None] | None = None) -> ColmapExport:
    """Write the map ``source`` as a COLMAP model in the folder ``output`` (see the module
    docstring); the folder is written beside it and renamed into place. ``undistort``:
    pinhole cameras, the images of distorted ones resampled and encoded as JPEG at
    ``jpeg_quality``."""
    if voxel <= 0:
        raise ToolUsageError(f"voxel must be positive, got {voxel}")

    def write(folder: Path) -> ColmapExport:
        with open_map(source) as sfmap:
            return _write(sfmap, folder, binary, voxel, progress, undistort, jpeg_quality)

    report = write_export_folder(Path(output), overwrite, _EXPORT_ENTRIES, "COLMAP", write)
    report.output = str(output)
    return report


#: What an export folder holds; --overwrite replaces no folder with anything else in it.
_EXPORT_ENTRIES = frozenset({"images", "datum.json", "cameras.txt", "images.txt",
                             "points3D.txt", "cameras.bin", "images.bin", "points3D.bin"})


def _write(sfmap: SfMap, folder: Path, binary: bool, voxel: float,
           progress: Callable[[int], None] | None, undistort: bool, jpeg_quality: int
           ) -> ColmapExport:
    report = ColmapExport(output=str(folder), binary=binary)
    table = sfmap.frames
    used = dict.fromkeys(str(c) for c in table.camera_id)  # image cameras, not depth grids
    camera_ids = {cid: k + 1 for k, cid in enumerate(used)}
    undistorters = {cid: Undistorter(sfmap.cameras[cid]) for cid in used} if undistort else {}
    exported = {cid: undistorters[cid].camera if undistorters else sfmap.cameras[cid]
                for cid in used}
    images = folder / "images"
    images.mkdir()
    names, cells = [], DepthCells()
    for i in range(len(table.frame_id)):
        data = sfmap.image_bytes(i)
        undistorter = undistorters.get(str(table.camera_id[i]))
        if undistorter is not None and undistorter.distorted:
            data = encode_jpeg(undistorter(sfmap.image(i)), jpeg_quality)
        name = f"{table.frame_id[i]}{EXTENSIONS.get(image_codec(data) or 'jpeg', '.jpg')}"
        (images / name).write_bytes(data)
        names.append(name)
        cells.add(sfmap, i)
        if progress is not None:
            progress(1)
    cloud = cells.merged(voxel)
    points, colours, tracks = cloud.points, cloud.colours, _tracks(cloud)
    errors = _merge_errors(sfmap, exported, cloud.cells, cloud.frames, cloud.group, points)
    observed = _observations(sfmap, exported, points, tracks)
    cameras = [(camera_ids[cid], exported[cid]) for cid in used]
    poses = [world_to_camera(T) for T in table.T_world_cam]
    frame_camera = [camera_ids[str(c)] for c in table.camera_id]
    if binary:
        _cameras_bin(folder / "cameras.bin", cameras)
        _images_bin(folder / "images.bin", poses, frame_camera, names, observed)
        _points_bin(folder / "points3D.bin", points, colours, errors, tracks, observed)
    else:
        _cameras_txt(folder / "cameras.txt", cameras)
        _images_txt(folder / "images.txt", poses, frame_camera, names, observed)
        _points_txt(folder / "points3D.txt", points, colours, errors, tracks, observed)
    (folder / "datum.json").write_text(json.dumps(sfmap.datum.to_dict(), indent=2) + "\n")
    report.cameras, report.images, report.points = len(cameras), len(names), len(points)
    report.undistorted = sum(u.distorted for u in undistorters.values())
    report.observations = sum(len(t) for t in tracks)
    without_depth = int((~np.asarray(table.has_depth, bool)).sum())
    report.not_carried = {k: v for k, v in {
        "descriptor sets": len(sfmap.descriptor_sets),
        "frames with depth sigma": int(np.asarray(table.has_depth_sigma, bool).sum()),
        "sessions (all images in one model)": len(sfmap.sessions),
        "frames without depth (registered, no points)": without_depth}.items() if v}
    return report


def _tracks(cloud: VoxelCloud) -> list[NDArray[np.intp]]:
    """The frames that saw each point, once each."""
    order = np.lexsort((cloud.frames, cloud.group))
    pairs = np.unique(np.column_stack([cloud.group[order], cloud.frames[order]]), axis=0)
    starts = np.searchsorted(pairs[:, 0], np.arange(len(cloud.points) + 1))
    return [pairs[starts[k]:starts[k + 1], 1] for k in range(len(cloud.points))]


def _merge_errors(sfmap: SfMap, cameras: dict[str, Camera], world: NDArray[np.float64],
                  frames: NDArray[np.intp], group: NDArray[np.intp],
                  points: NDArray[np.float64]) -> NDArray[np.float64]:
    """RMS over each point's cells of the pixel distance, in the cell's frame (seen by its
    exported camera), between the cell and the point."""
    squared = np.zeros(len(points))
    counts = np.bincount(group, minlength=len(points)).astype(np.float64)
    for i in np.unique(frames):
        mine = frames == i
        frame = sfmap.frame(int(i))
        camera = cameras[frame.camera_id]
        seen_cell, ok_cell = _project(camera, frame.T_world_cam, world[mine])
        seen_point, ok_point = _project(camera, frame.T_world_cam, points[group[mine]])
        distance = np.where(ok_cell & ok_point,
                            np.linalg.norm(seen_cell - seen_point, axis=1), 0.0)
        np.add.at(squared, group[mine], distance ** 2)
    return np.sqrt(squared / np.maximum(counts, 1))


def _project(camera: Camera, T_world_cam: NDArray[np.float64], world: NDArray[np.float64]
             ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    T = np.asarray(T_world_cam, np.float64)
    local = (world - T[:3, 3]) @ T[:3, :3]
    pixels, seen = camera.project(local)
    return pixels, seen & (local[:, 2] > 0)


def _observations(sfmap: SfMap, cameras: dict[str, Camera], points: NDArray[np.float64],
                  tracks: list[NDArray[np.intp]]) -> list[list[tuple[float, float, int]]]:
    """Per frame, its 2-D observations ``(x, y, point id)`` in COLMAP's pixel convention
    (the points' projections through the exported cameras); points a frame cannot see drop
    out of its track."""
    seen: list[list[tuple[float, float, int]]] = [[] for _ in range(len(sfmap.frames.frame_id))]
    by_frame: dict[int, list[int]] = {}
    for point, track in enumerate(tracks):
        for i in track:
            by_frame.setdefault(int(i), []).append(point)
    for i, ids in by_frame.items():
        frame = sfmap.frame(i)
        pixels, ok = _project(cameras[frame.camera_id], frame.T_world_cam, points[ids])
        for (x, y), good, point in zip(pixels, ok, ids):
            if good:
                seen[i].append((float(x) + 0.5, float(y) + 0.5, point + 1))
    kept = {(i, p - 1) for i, obs in enumerate(seen) for _, _, p in obs}
    for point, track in enumerate(tracks):
        tracks[point] = np.array([i for i in track if (int(i), point) in kept], np.intp)
    return seen


def world_to_camera(T_world_cam: NDArray[np.float64]) -> tuple[list[float], list[float]]:
    """``(qw, qx, qy, qz)`` (``qw >= 0``) and ``t`` of the world-to-camera transform."""
    t, q = pose_parts(invert_pose(T_world_cam))
    return [float(v) for v in q], [float(v) for v in t]


def _observation_index(observed: list[list[tuple[float, float, int]]]
                       ) -> dict[tuple[int, int], int]:
    """(frame row, point id) -> the index of that observation in the frame's 2-D points."""
    return {(i, p): k for i, obs in enumerate(observed) for k, (_, _, p) in enumerate(obs)}


def _cameras_txt(path: Path, cameras: list[tuple[int, Camera]]) -> None:
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(cameras)}"]
    for cid, camera in cameras:
        params = " ".join(repr(p) for p in colmap_camera_params(camera))
        lines.append(f"{cid} {camera.model} {camera.width} {camera.height} {params}")
    path.write_text("\n".join(lines) + "\n")


def _images_txt(path: Path, poses: list[tuple[list[float], list[float]]], cameras: list[int],
                names: list[str], observed: list[list[tuple[float, float, int]]]) -> None:
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(names)}"]
    for i, ((q, t), cid, name) in enumerate(zip(poses, cameras, names)):
        lines.append(" ".join([str(i + 1), *map(repr, q), *map(repr, t), str(cid), name]))
        lines.append(" ".join(f"{x!r} {y!r} {p}" for x, y, p in observed[i]))
    path.write_text("\n".join(lines) + "\n")


def _points_txt(path: Path, points: NDArray[np.float64], colours: NDArray[np.uint8],
                errors: NDArray[np.float64], tracks: list[NDArray[np.intp]],
                observed: list[list[tuple[float, float, int]]]) -> None:
    index = _observation_index(observed)
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(points)}"]
    for k, (xyz, rgb, error, track) in enumerate(zip(points, colours, errors, tracks)):
        if not len(track):
            continue
        pairs = " ".join(f"{int(i) + 1} {index[(int(i), k + 1)]}" for i in track)
        lines.append(" ".join([str(k + 1), *(repr(float(v)) for v in xyz),
                               *(str(int(c)) for c in rgb), repr(float(error)), pairs]))
    path.write_text("\n".join(lines) + "\n")


def _cameras_bin(path: Path, cameras: list[tuple[int, Camera]]) -> None:
    with open(path, "wb") as out:
        out.write(struct.pack("<Q", len(cameras)))
        for cid, camera in cameras:
            params = colmap_camera_params(camera)
            out.write(struct.pack("<iiQQ", cid, _MODEL_IDS[camera.model], camera.width,
                                  camera.height))
            out.write(struct.pack(f"<{len(params)}d", *params))


def _images_bin(path: Path, poses: list[tuple[list[float], list[float]]], cameras: list[int],
                names: list[str], observed: list[list[tuple[float, float, int]]]) -> None:
    with open(path, "wb") as out:
        out.write(struct.pack("<Q", len(names)))
        for i, ((q, t), cid, name) in enumerate(zip(poses, cameras, names)):
            out.write(struct.pack("<I7di", i + 1, *q, *t, cid))
            out.write(name.encode() + b"\0")
            out.write(struct.pack("<Q", len(observed[i])))
            out.writelines(struct.pack("<ddq", x, y, p) for x, y, p in observed[i])


def _points_bin(path: Path, points: NDArray[np.float64], colours: NDArray[np.uint8],
                errors: NDArray[np.float64], tracks: list[NDArray[np.intp]],
                observed: list[list[tuple[float, float, int]]]) -> None:
    index = _observation_index(observed)
    kept = [k for k, track in enumerate(tracks) if len(track)]
    with open(path, "wb") as out:
        out.write(struct.pack("<Q", len(kept)))
        for k in kept:
            out.write(struct.pack("<Q3d3Bd", k + 1, *points[k], *colours[k], errors[k]))
            out.write(struct.pack("<Q", len(tracks[k])))
            out.writelines(struct.pack("<ii", int(i) + 1, index[(int(i), k + 1)])
                           for i in tracks[k])
