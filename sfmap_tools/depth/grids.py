"""Depth for map frames: lift any depth source to 3-D points, reduce them onto the coarse grid.

The grid reduction is invalid-aware and robust: each grid cell takes the median z of the points
that project into it, and a cell with fewer than ``min_samples`` points is invalid (0). Dense
depth images, stereo and sparse SfM points all go through the same path, so a grid always means
"median metric z-depth along the optical axis of the points seen through that cell".
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

from ..common.textio import listed_file

__all__ = ["DEFAULT_GRID_SCALE", "DepthSamples", "DepthUnavailable", "backproject_depth",
           "backproject_depth_image", "grid_camera", "image_rays", "pixel_rays", "points_to_grid",
           "read_depth_image", "samples_to_grid"]

DEFAULT_GRID_SCALE = 8


@dataclass(frozen=True)
class DepthSamples:
    """Estimated depth of a frame: camera-frame points (M, 3), the relative 1-sigma
    uncertainty of each point's depth (M,), and how many points a grid cell needs.
    ``anchors`` (K, 3) with ``anchor_sigma`` (K,) are sparse points measured another way
    (tracked corners or matched features, triangulated) that fill the cells the dense points
    leave empty, one point sufficing."""

    points: NDArray[np.float64]
    sigma: NDArray[np.float64]
    min_samples: int = 1
    anchors: NDArray[np.float64] | None = None
    anchor_sigma: NDArray[np.float64] | None = None

    def to_grid(self, grid: Camera, min_samples: int = 1
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The grid's median depth and relative sigma (NaN where invalid): the dense points
        where a cell has ``max(min_samples, self.min_samples)`` of them, else the anchors."""
        depth, sigma = samples_to_grid(self.points, self.sigma, grid,
                                       max(min_samples, self.min_samples))
        if self.anchors is not None and len(self.anchors):
            anchor_sigma = (np.full(len(self.anchors), np.nan) if self.anchor_sigma is None
                            else self.anchor_sigma)
            sparse, sparse_sigma = samples_to_grid(self.anchors, anchor_sigma, grid, 1)
            empty = ~np.isfinite(depth)
            depth = np.where(empty, sparse, depth)
            sigma = np.where(empty, sparse_sigma, sigma)
        return depth, sigma


class DepthUnavailable(Exception):
    """A frame's depth cannot be used: ``reason`` is what a summary counts, ``subject`` (a
    file name) an example of it, both in the message."""

    def __init__(self, reason: str, subject: str | None = None) -> None:
        super().__init__(reason if subject is None else f"{reason} ({subject})")
        self.reason, self.subject = reason, subject


def grid_camera(camera: Camera, scale: int = DEFAULT_GRID_SCALE) -> Camera:
    """The pinhole camera of a 1/``scale`` depth grid for ``camera`` (rounded cell counts)."""
    width = max(round(camera.width / scale), 1)
    height = max(round(camera.height / scale), 1)
    return camera.scaled(f"{camera.camera_id}-depth", width, height)


def pixel_rays(pixels: NDArray[np.generic], camera: Camera) -> NDArray[np.float64]:
    """Normalised image coordinates (M, 2) of pixels (M, 2) through the camera's model (any
    spec model, fisheye included); a pixel's ray is ``[x, y, 1]``; NaN rows where it has no
    forward ray."""
    return camera.normalised_rays(np.asarray(pixels, dtype=np.float64).reshape(-1, 2))


@functools.lru_cache(maxsize=4)
def image_rays(camera: Camera) -> NDArray[np.float64]:
    """:func:`pixel_rays` of every pixel of the camera's image, (H, W, 2), read-only; made once
    per camera, as every depth image of a capture needs the same (undistorting a 640x480
    image's pixels takes 0.2 s, four fifths of an RGB-D build's time before)."""
    v, u = np.mgrid[0:camera.height, 0:camera.width]
    rays = pixel_rays(np.stack([u.ravel(), v.ravel()], axis=1), camera)
    rays = rays.reshape(camera.height, camera.width, 2)
    rays.setflags(write=False)
    return rays


def read_depth_image(path: Path, encoding: str, unit_m: float = 1.0) -> NDArray[np.float64]:
    """A z-depth image in metres (NaN or 0 invalid) from ``.npy`` float metres or a 16-bit PNG
    of ``unit_m`` counts; :class:`DepthUnavailable` names what is wrong with the file."""
    if not listed_file(path):
        raise DepthUnavailable("depth file missing", path.name[:200])
    if encoding == "npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DepthUnavailable(f"depth .npy unreadable ({type(exc).__name__})") from None
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise DepthUnavailable(f"depth .npy is {depth.dtype} {depth.shape}, expected a 2-D "
                                   "float image of metres")
        return depth.astype(np.float64)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DepthUnavailable("depth PNG unreadable")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise DepthUnavailable(f"depth PNG is {raw.dtype} with {raw.ndim} dimensions, expected "
                               "single-channel 16-bit")
    return raw.astype(np.float64) * unit_m


def backproject_depth_image(depth_m: NDArray[np.floating], camera: Camera
                            ) -> NDArray[np.float64]:
    """3-D points of a depth image taken through ``camera``'s view, at the camera's resolution
    or another one of the same aspect ratio (phone LiDAR: 256x192 beside 1920x1440 RGB): then
    the camera's intrinsics are scaled to the depth image's size (:meth:`Camera.resized`).
    A depth image of another aspect ratio raises :class:`DepthUnavailable`."""
    height, width = np.shape(depth_m)[:2]
    if (height, width) != (camera.height, camera.width):
        ratio = (width / height) / (camera.width / camera.height)
        if abs(ratio - 1) > 0.01:
            raise DepthUnavailable(f"depth image {width}x{height} does not have the image's "
                                   f"aspect ratio ({camera.width}x{camera.height})")
        camera = camera.resized(width, height)
    depth = np.asarray(depth_m, np.float64)
    return backproject_depth(np.where(np.isfinite(depth), depth, 0.0), camera)


def backproject_depth(depth_m: NDArray[np.floating], camera: Camera,
                      T_target_source: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """3-D points (M, 3) of the valid pixels of a z-depth image taken by ``camera``.

    Rays come from ``camera``'s model (pixels without a forward ray are left out);
    ``T_target_source`` (4x4) moves the points
    into another camera's frame (e.g. from an unregistered depth sensor to the colour camera).
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.shape != (camera.height, camera.width):
        raise ValueError(f"depth image is {depth.shape[1]}x{depth.shape[0]}, its camera "
                         f"{camera.camera_id} is {camera.width}x{camera.height}")
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    z = depth[v, u]
    rays = image_rays(camera)[v, u]
    forward = np.isfinite(rays).all(axis=1)
    points = np.column_stack([rays[forward] * z[forward, None], z[forward]])
    if T_target_source is not None:
        points = points @ T_target_source[:3, :3].T + T_target_source[:3, 3]
    return points


def _cells(points: NDArray[np.float64], grid: Camera
           ) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Flat grid cell of each point and which points are finite, in front and on the grid."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    usable = np.isfinite(points).all(axis=1) & (points[:, 2] > 0)
    (fx, fy), (cx, cy) = grid.focal, grid.principal_point
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(np.where(usable, fx * points[:, 0] / points[:, 2] + cx, -1))
        v = np.rint(np.where(usable, fy * points[:, 1] / points[:, 2] + cy, -1))
    inside = usable & (u >= 0) & (u < grid.width) & (v >= 0) & (v < grid.height)
    return np.where(inside, v * grid.width + u, 0).astype(np.int64), inside


def _cell_median(cell: NDArray[np.int64], values: NDArray[np.float64], grid: Camera,
                 min_samples: int) -> NDArray[np.float64]:
    """Median of ``values`` per cell; NaN where a cell has fewer than ``min_samples``."""
    out = np.full((grid.height, grid.width), np.nan)
    if len(cell) == 0:
        return out
    order = np.lexsort((values, cell))
    cell, values = cell[order], values[order]
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
    counts = np.diff(np.r_[starts, len(cell)])
    median = 0.5 * (values[starts + (counts - 1) // 2] + values[starts + counts // 2])
    keep = counts >= min_samples
    out.reshape(-1)[cell[starts[keep]]] = median[keep]
    return out


def points_to_grid(points: NDArray[np.float64], grid: Camera, min_samples: int = 1,
                   ) -> NDArray[np.float64]:
    """Median z per grid cell of camera-frame points (M, 3); NaN where fewer than
    ``min_samples``."""
    cell, inside = _cells(points, grid)
    z = np.asarray(points, dtype=np.float64).reshape(-1, 3)[:, 2]
    return _cell_median(cell[inside], z[inside], grid, min_samples)


def samples_to_grid(points: NDArray[np.float64], sigma: NDArray[np.float64], grid: Camera,
                    min_samples: int = 1) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`points_to_grid` and the median relative sigma of the same cells (NaN elsewhere,
    and where the points' sigmas are unknown)."""
    cell, inside = _cells(points, grid)
    z = np.asarray(points, dtype=np.float64).reshape(-1, 3)[:, 2]
    depth = _cell_median(cell[inside], z[inside], grid, min_samples)
    spread = _cell_median(cell[inside], np.asarray(sigma, np.float64)[inside], grid, min_samples)
    return depth, np.where(np.isfinite(depth), spread, np.nan)
