"""Export a map as a nerfstudio dataset (``sfmap export MAP --to nerfstudio -o DIR``).

``DIR/transforms.json`` in nerfstudio's convention (what ``ns-train`` and the splatting tools
that read nerfstudio data take): ``camera_model`` (``OPENCV``, ``OPENCV_FISHEYE`` or
``PINHOLE``; other models are refused by name), intrinsics at the top level when every frame
has one camera, else per frame, with principal points in COLMAP's half-integer convention
(+0.5 px); per frame ``file_path`` (``images/<frame id>`` as stored) and ``transform_matrix``,
camera-to-world with OpenGL camera axes (``T_world_cam @ diag(1, -1, -1, 1)``). The world is
the map's: for a geo-referenced map, ENU metres around the datum origin (``datum.json``
beside it). Frames with depth get ``depth_file_path`` (``depth/<frame id>.png``, 16-bit
millimetres at the depth grid's resolution, nerfstudio's default ``depth_unit_scale_factor``
0.001, so cells beyond 65.5 m are left out and counted; nerfstudio resizes depth to the
image). The depth cells of all frames, merged per ``voxel`` (map units, default 0.1) with
their images' colours, become ``sparse_pc.ply`` (``ply_file_path``), the cloud nerfstudio's
splatting methods start from; a map without depth gets none.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sfmap_format import Camera, SfMap, open_map
from sfmap_format.codecs import depth_to_counts, encode_depth_png, image_codec

from ..common.errors import ToolUsageError
from ..common.ply import write_ply_vertices
from .cloud import VoxelSums
from .colmap import EXTENSIONS, colmap_camera_params
from .folder import write_export_folder

__all__ = ["NerfstudioExport", "export_nerfstudio"]

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_EXPORT_ENTRIES = frozenset({"transforms.json", "images", "depth", "datum.json",
                             "sparse_pc.ply"})
#: Depth counts per metre in the exported PNGs (nerfstudio's default unit, millimetres).
DEPTH_UNIT_M = 0.001


@dataclass
class NerfstudioExport:
    """What an export wrote and what nerfstudio's format could not carry."""

    output: str
    images: int = 0
    depth_images: int = 0
    depth_cells_beyond_range: int = 0
    points: int = 0
    not_carried: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"output": self.output, "format": "nerfstudio", "images": self.images,
                "depth_images": self.depth_images, "points": self.points,
                "not_carried": self.not_carried}


def nerfstudio_intrinsics(camera: Camera) -> dict[str, Any]:
    """The camera as nerfstudio's intrinsics keys (COLMAP's pixel convention)."""
    params = colmap_camera_params(camera)
    base = {"w": camera.width, "h": camera.height}
    if camera.model == "PINHOLE":
        fx, fy, cx, cy = params
        return {"camera_model": "PINHOLE", "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, **base}
    if camera.model == "OPENCV":
        fx, fy, cx, cy, k1, k2, p1, p2 = params
        return {"camera_model": "OPENCV", "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy,
                "k1": k1, "k2": k2, "p1": p1, "p2": p2, **base}
    if camera.model == "OPENCV_FISHEYE":
        fx, fy, cx, cy, k1, k2, k3, k4 = params
        return {"camera_model": "OPENCV_FISHEYE", "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy,
                "k1": k1, "k2": k2, "k3": k3, "k4": k4, **base}
    raise ToolUsageError(f"camera {camera.camera_id}: nerfstudio has no {camera.model} model "
                         "(OPENCV, OPENCV_FISHEYE, PINHOLE)")


def export_nerfstudio(source: str | os.PathLike[str], output: str | os.PathLike[str], *,
                      voxel: float = 0.1, overwrite: bool = False,
                      progress: Callable[[int], None] | None = None) -> NerfstudioExport:
    """Write the map ``source`` as a nerfstudio dataset in the folder ``output``."""
    if voxel <= 0:
        raise ToolUsageError(f"voxel must be positive, got {voxel}")

    def write(folder: Path) -> NerfstudioExport:
        with open_map(source) as sfmap:
            return _write(sfmap, folder, voxel, progress)

    report = write_export_folder(Path(output), overwrite, _EXPORT_ENTRIES, "nerfstudio", write)
    report.output = str(output)
    return report


def _write(sfmap: SfMap, folder: Path, voxel: float,
           progress: Callable[[int], None] | None) -> NerfstudioExport:
    table = sfmap.frames
    used = list(dict.fromkeys(str(c) for c in table.camera_id))
    intrinsics = {cid: nerfstudio_intrinsics(sfmap.cameras[cid]) for cid in used}
    (folder / "images").mkdir()
    report = NerfstudioExport(output=str(folder), images=len(table.frame_id))
    frames, cells = [], VoxelSums(voxel)
    for i in range(len(table.frame_id)):
        data, frame_id = sfmap.image_bytes(i), str(table.frame_id[i])
        name = f"images/{frame_id}{EXTENSIONS.get(image_codec(data) or 'jpeg', '.jpg')}"
        (folder / name).write_bytes(data)
        entry: dict[str, Any] = {
            "file_path": name,
            "transform_matrix": (np.asarray(table.T_world_cam[i]) @ GL_FROM_CV).tolist()}
        if len(used) > 1:
            entry.update(intrinsics[str(table.camera_id[i])])
        depth = sfmap.depth(i)
        if depth is not None:
            (folder / "depth").mkdir(exist_ok=True)
            metres = np.where(depth.valid, depth.metres, 0.0)
            report.depth_cells_beyond_range += int((metres / DEPTH_UNIT_M >= 65535).sum())
            counts = depth_to_counts(metres, DEPTH_UNIT_M)
            entry["depth_file_path"] = f"depth/{frame_id}.png"
            (folder / entry["depth_file_path"]).write_bytes(encode_depth_png(counts))
            report.depth_images += 1
            cells.add(sfmap, i, depth)
        frames.append(entry)
        if progress is not None:
            progress(1)
    transforms: dict[str, Any] = {**(intrinsics[used[0]] if len(used) == 1 else {}),
                                  "frames": frames}
    if report.depth_images:
        transforms["depth_unit_scale_factor"] = DEPTH_UNIT_M
        points, colours = cells.merged()
        write_ply_vertices(folder / "sparse_pc.ply", points, colours)
        transforms["ply_file_path"], report.points = "sparse_pc.ply", len(points)
    (folder / "transforms.json").write_text(json.dumps(transforms, indent=2) + "\n")
    (folder / "datum.json").write_text(json.dumps(sfmap.datum.to_dict(), indent=2) + "\n")
    report.not_carried = {k: v for k, v in {
        "descriptor sets": len(sfmap.descriptor_sets),
        "frames with depth sigma": int(np.asarray(table.has_depth_sigma, bool).sum()),
        "sessions (one dataset)": len(sfmap.sessions) if len(sfmap.sessions) > 1 else 0,
        "times (nerfstudio has none)": len(table.frame_id),
        "depth cells beyond 65.5 m (16-bit millimetres)": report.depth_cells_beyond_range,
    }.items() if v}
    return report
