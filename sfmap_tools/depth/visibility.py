"""Which points of a cloud without visibility lists a camera sees (``sparse_pc.ply`` and
other clouds that do not say which photos observed each point).

A point projected into a frame is visible when it lies in front of the camera, inside the
image, and no point of the cloud lies clearly in front of it in the same part of the image: a
coarse z-buffer keeps, per cell of ``cell_px`` pixels, the nearest depth, and a point more
than ``tolerance`` (relative) farther than its cell's nearest is hidden. A sparse SfM cloud
has points on most surfaces that occlude others, so this drops the points seen through an
object while keeping the surfaces a camera faces; it cannot know of a surface with no point
on it. Why the cell alone and not its neighbours too: on the nerfstudio phone capture of
``../shared/data/formats`` (11 photos, 28,162 points), the grey level of the points kept this
way correlates with the image's at 0.65 and that of the dropped ones at 0.32 (0.17-0.18 for
points projected into a wrong photo); taking the 8 neighbouring cells as well keeps 8,200
points a photo instead of 14,500 and drops points that do agree with the image (0.48), the
slanted surfaces seen at a grazing angle.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

__all__ = ["points_in_front", "visible_points"]

#: Relative depth margin behind the nearest point around that still counts as the same surface.
DEFAULT_TOLERANCE = 0.1


def points_in_front(world: NDArray[np.float64], T_world_cam: NDArray[np.float64]
                    ) -> NDArray[np.float64]:
    """World points (N, 3) in the frame of the camera at ``T_world_cam``: the finite ones in
    front of it (M, 3)."""
    local = (np.asarray(world, np.float64).reshape(-1, 3) - T_world_cam[:3, 3]) \
        @ T_world_cam[:3, :3]
    return local[np.isfinite(local).all(axis=1) & (local[:, 2] > 0)]


def visible_points(world: NDArray[np.float64], T_world_cam: NDArray[np.float64],
                   camera: Camera, *, cell_px: int | None = None,
                   tolerance: float = DEFAULT_TOLERANCE) -> NDArray[np.float64]:
    """The points of ``world`` (N, 3) that ``camera`` at ``T_world_cam`` sees, in its frame
    (M, 3). ``cell_px`` defaults to 1/80 of the image's longer side (at least 4 px)."""
    local = points_in_front(world, T_world_cam)
    pixels, projects = camera.project(local)
    inside = projects & (pixels[:, 0] >= -0.5) & (pixels[:, 0] < camera.width - 0.5) \
        & (pixels[:, 1] >= -0.5) & (pixels[:, 1] < camera.height - 0.5)
    local, pixels = local[inside], pixels[inside]
    if len(local) == 0:
        return local
    cell = cell_px or max(4, round(max(camera.width, camera.height) / 80))
    columns, rows = -(-camera.width // cell), -(-camera.height // cell)
    u = np.clip(((pixels[:, 0] + 0.5) // cell).astype(np.int64), 0, columns - 1)
    v = np.clip(((pixels[:, 1] + 0.5) // cell).astype(np.int64), 0, rows - 1)
    nearest = np.full(rows * columns, np.inf)
    np.minimum.at(nearest, v * columns + u, local[:, 2])
    return local[local[:, 2] <= nearest[v * columns + u] * (1 + tolerance)]
