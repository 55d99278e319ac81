"""Export a map as a kapture 1.1 dataset (``sfmap export MAP --to kapture -o DIR``).

``DIR/sensors/`` gets ``sensors.txt`` (one camera sensor per image camera, its id the map's
camera id, COLMAP's models and half-integer pixel centres: +0.5 px), ``trajectories.txt``
(world-to-camera ``qw qx qy qz tx ty tz`` per frame, in the map's world frame),
``records_camera.txt`` and the images as stored under ``records_data/`` (``<frame id>`` and
the codec's extension); timestamps are the frames' nanoseconds. Depth grids become kapture
depth maps: one ``depth`` sensor per grid camera (registered to its image camera: the same
pose, given in ``trajectories.txt`` too), ``records_depth.txt`` and raw float32 metres
``records_data/<frame id>.depth`` (0 where the grid has no depth), and all frames' depth cells
merged per ``voxel`` (map units, default 0.1) with the images' colours become the sparse
model's ``reconstruction/points3d.txt`` (``X, Y, Z, R, G, B`` in the world; no observations,
which would need keypoint files), the structure kapture's localization tools start from. A
geo-referenced map adds a ``gnss`` sensor (EPSG:4326) with each frame's camera position as a
record (``lon, lat, h``), which is how kapture carries geodesy; the datum itself is kept in
``DIR/datum.json``. The kapture importer reads all of it back (``sfmap build --format
kapture``), keeping poses, intrinsics, times and image bytes.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sfmap_format import SfMap, open_map
from sfmap_format.codecs import image_codec
from sfmap_format.geodesy import enu2geodetic

from ..common.errors import ToolUsageError
from .cloud import VoxelSums
from .colmap import EXTENSIONS, colmap_camera_params, world_to_camera
from .folder import write_export_folder

__all__ = ["KaptureExport", "export_kapture"]

_HEADER = "# kapture format: 1.1\n"
#: What an export folder holds; --overwrite replaces no folder with anything else in it.
_EXPORT_ENTRIES = frozenset({"sensors", "reconstruction", "datum.json"})


@dataclass
class KaptureExport:
    """What an export wrote and what kapture could not carry."""

    output: str
    sensors: int = 0
    images: int = 0
    depth_maps: int = 0
    points: int = 0
    gnss_records: int = 0
    not_carried: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"output": self.output, "format": "kapture", "sensors": self.sensors,
                "images": self.images, "depth_maps": self.depth_maps,
                "points3d": self.points, "gnss_records": self.gnss_records,
                "not_carried": self.not_carried}


def export_kapture(source: str | os.PathLike[str], output: str | os.PathLike[str], *,
                   voxel: float = 0.1, overwrite: bool = False,
                   progress: Callable[[int], None] | None = None) -> KaptureExport:
    """Write the map ``source`` as a kapture dataset in the folder ``output`` (see the
    module docstring); the folder is written beside it and renamed into place."""
    if voxel <= 0:
        raise ToolUsageError(f"voxel must be positive, got {voxel}")

    def write(folder: Path) -> KaptureExport:
        with open_map(source) as sfmap:
            return _write(sfmap, folder, voxel, progress)

    report = write_export_folder(Path(output), overwrite, _EXPORT_ENTRIES, "kapture", write)
    report.output = str(output)
    return report


def _write(sfmap: SfMap, folder: Path, voxel: float,
           progress: Callable[[int], None] | None) -> KaptureExport:
    sensors = folder / "sensors"
    data = sensors / "records_data"
    data.mkdir(parents=True)
    table = sfmap.frames
    used = list(dict.fromkeys(str(c) for c in table.camera_id))
    lines = [_HEADER + "# sensor_id, name, sensor_type, [sensor_params]+"]
    for cid in used:
        camera = sfmap.cameras[cid]
        params = ", ".join(repr(p) for p in colmap_camera_params(camera))
        lines.append(f"{cid}, , camera, {camera.model}, {camera.width}, {camera.height}, "
                     f"{params}")
    grids = list(dict.fromkeys(str(c) for c in table.depth_camera_id if c))
    for gid in grids:
        depth_camera = sfmap.cameras[gid]
        params = ", ".join(repr(p) for p in colmap_camera_params(depth_camera))
        lines.append(f"{gid}, , depth, {depth_camera.model}, {depth_camera.width}, "
                     f"{depth_camera.height}, {params}")
    geodetic = sfmap.datum.is_geodetic
    if geodetic:
        lines.append("gnss, , gnss, EPSG:4326")
    trajectories = [_HEADER + "# timestamp, device_id, qw, qx, qy, qz, tx, ty, tz"]
    records = [_HEADER + "# timestamp, device_id, image_path"]
    depth_records = [_HEADER + "# timestamp, device_id, depth_map_path"]
    cells = VoxelSums(voxel)
    for i in range(len(table.frame_id)):
        image = sfmap.image_bytes(i)
        name = f"{table.frame_id[i]}{EXTENSIONS.get(image_codec(image) or 'jpeg', '.jpg')}"
        (data / name).write_bytes(image)
        stamp, cid = int(table.timestamp_ns[i]), str(table.camera_id[i])
        q, t = world_to_camera(table.T_world_cam[i])
        pose = [*map(repr, q), *map(repr, t)]
        trajectories.append(", ".join([str(stamp), cid, *pose]))
        records.append(f"{stamp}, {cid}, {name}")
        grid = sfmap.depth(i) if table.depth_camera_id[i] else None
        if grid is not None:
            depth_name = f"{table.frame_id[i]}.depth"
            np.nan_to_num(grid.metres, nan=0.0).astype("<f4").tofile(data / depth_name)
            trajectories.append(", ".join([str(stamp), grid.camera.camera_id, *pose]))
            depth_records.append(f"{stamp}, {grid.camera.camera_id}, {depth_name}")
            cells.add(sfmap, i, grid)
        if progress is not None:
            progress(1)
    (sensors / "sensors.txt").write_text("\n".join(lines) + "\n")
    (sensors / "trajectories.txt").write_text("\n".join(trajectories) + "\n")
    (sensors / "records_camera.txt").write_text("\n".join(records) + "\n")
    if len(depth_records) > 1:
        (sensors / "records_depth.txt").write_text("\n".join(depth_records) + "\n")
    report = KaptureExport(output=str(folder), sensors=len(used) + len(grids) + geodetic,
                           images=len(table.frame_id), depth_maps=len(depth_records) - 1)
    if report.depth_maps:
        report.points = _points3d(cells, folder / "reconstruction" / "points3d.txt")
    if geodetic:
        report.gnss_records = _gnss(sfmap, sensors / "records_gnss.txt")
    (folder / "datum.json").write_text(json.dumps(sfmap.datum.to_dict(), indent=2) + "\n")
    report.not_carried = {k: v for k, v in {
        "descriptor sets": len(sfmap.descriptor_sets),
        "depth sigma (kapture depth maps have none)": int(np.asarray(
            table.has_depth_sigma).sum()),
        "sessions (one dataset)": len(sfmap.sessions) if len(sfmap.sessions) > 1 else 0,
    }.items() if v}
    return report


def _points3d(cells: VoxelSums, path: Path) -> int:
    """The depth cells merged per voxel as kapture's ``points3d.txt``; the point count."""
    points, colours = cells.merged()
    rows = [_HEADER + "# X, Y, Z, R, G, B"]
    rows += [", ".join([*(repr(float(c)) for c in point), *(str(int(c)) for c in colour)])
             for point, colour in zip(points, colours)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(rows) + "\n")
    return len(points)


def _gnss(sfmap: SfMap, path: Path) -> int:
    """Each frame's camera position as a GNSS record (lon, lat, height), EPSG:4326."""
    table = sfmap.frames
    lat, lon, height = enu2geodetic(table.T_world_cam[:, :3, 3], *sfmap.datum.origin,
                                    sfmap.datum.crs)
    rows = [_HEADER + "# timestamp, device_id, x, y, z, utc, dop"]
    for stamp, x, y, z in zip(table.timestamp_ns, np.atleast_1d(lon), np.atleast_1d(lat),
                              np.atleast_1d(height)):
        rows.append(f"{int(stamp)}, gnss, {float(x)!r}, {float(y)!r}, {float(z)!r}, 0, 0")
    path.write_text("\n".join(rows) + "\n")
    return len(rows) - 1
