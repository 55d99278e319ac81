"""Undistorted images for tools that read pinhole cameras only (``sfmap export --to colmap
--undistort``: the reference Gaussian-splatting trainer, graphdeco-inria's, refuses any
other model).

A distorted camera becomes the pinhole camera of the same size and principal point with the
widest view in which every pixel has a source pixel, as COLMAP's ``image_undistorter`` leaves
no blank pixel by default (it crops; this keeps the size and narrows the view instead). Each
image is resampled through the camera's own model (:meth:`sfmap_format.Camera.project`), so any
model of the spec, fisheye included, undistorts the same way.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

from ..common.errors import ToolUsageError

__all__ = ["Undistorter", "undistorted_camera"]

#: Points per image side tested for a source pixel.
_BORDER_SAMPLES = 256
#: Focal scales searched: the pinhole's focal is the camera's times a scale in this range.
_SCALES = (0.05, 20.0)


def _border(width: int, height: int) -> NDArray[np.float64]:
    """Pixel centres along the image's edge, corners included."""
    u = np.linspace(0.0, width - 1.0, _BORDER_SAMPLES)
    v = np.linspace(0.0, height - 1.0, _BORDER_SAMPLES)
    return np.concatenate([np.column_stack([u, np.zeros_like(u)]),
                           np.column_stack([u, np.full_like(u, height - 1.0)]),
                           np.column_stack([np.zeros_like(v), v]),
                           np.column_stack([np.full_like(v, width - 1.0), v])])


def _source_pixels(camera: Camera, pinhole: Camera, pixels: NDArray[np.float64],
                   check: bool = False) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Where ``pinhole``'s pixels (M, 2) lie in ``camera``'s image, and whether they do;
    ``check``: only where the camera's model maps the ray there one to one (a distortion
    polynomial folds back into the image far outside its view)."""
    (fx, fy), (cx, cy) = pinhole.focal, pinhole.principal_point
    rays = np.column_stack([(pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy])
    found, ok = camera.project(np.column_stack([rays, np.ones(len(rays))]))
    inside = ok & (found[:, 0] >= -0.5) & (found[:, 0] <= camera.width - 0.5) \
        & (found[:, 1] >= -0.5) & (found[:, 1] <= camera.height - 0.5)
    if check:
        back = camera.normalised_rays(np.where(inside[:, None], found, 0.0))
        with np.errstate(invalid="ignore"):
            inside &= np.abs(back - rays).max(axis=1) <= 1e-6 * (1 + np.abs(rays).max(axis=1))
    return found, inside


def undistorted_camera(camera: Camera) -> Camera:
    """The pinhole camera (same id, size and principal point) with the widest view whose
    every pixel ``camera`` sees (see the module docstring); an undistorted camera as the
    pinhole it is."""
    ideal = camera.ideal_pinhole()
    if not camera.is_distorted:
        return ideal
    (fx, fy), (cx, cy) = ideal.focal, ideal.principal_point
    border = _border(camera.width, camera.height)

    def pinhole(scale: float) -> Camera:
        return Camera.pinhole(camera.camera_id, camera.width, camera.height, fx * scale,
                              fy * scale, cx, cy)

    def covered(scale: float) -> bool:
        return bool(_source_pixels(camera, pinhole(scale), border, check=True)[1].all())

    low, high = _SCALES
    if not covered(high):
        raise ToolUsageError(f"camera {camera.camera_id!r} ({camera.model}): no pinhole view "
                             "of its size lies inside its image, so it cannot be undistorted")
    if covered(low):
        return pinhole(low)
    for _ in range(40):  # bisection on the focal scale: a narrower view is covered
        middle = (low * high) ** 0.5
        low, high = (low, middle) if covered(middle) else (middle, high)
    return pinhole(high)


class Undistorter:
    """Resamples a distorted camera's images to :func:`undistorted_camera` (the maps made
    once; an undistorted camera's images need no resampling and get no maps)."""

    def __init__(self, camera: Camera) -> None:
        self.camera = undistorted_camera(camera)
        self.distorted = camera.is_distorted
        if not self.distorted:
            return
        u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64),
                           np.arange(camera.height, dtype=np.float64))
        found, _ = _source_pixels(camera, self.camera, np.column_stack([u.ravel(), v.ravel()]))
        shape = (camera.height, camera.width)
        self._map_x = found[:, 0].reshape(shape).astype(np.float32)
        self._map_y = found[:, 1].reshape(shape).astype(np.float32)

    def __call__(self, pixels: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """``pixels`` (H, W[, 3]) as the pinhole camera sees them."""
        if not self.distorted:
            return pixels
        return cv2.remap(pixels, self._map_x, self._map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
