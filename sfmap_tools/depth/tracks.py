"""The sparse tracker that bounds a plane sweep's depth range where a source has no 3-D points
of its own (``sfmap build --depth posed``, ``sfmap densify``).

A frame's corners (``cv2.goodFeaturesToTrack``) are tracked with pyramidal Lucas-Kanade into
the neighbours given, and back again: a track whose forward-backward error exceeds
``max_fb_error_px`` is dropped. Each kept track is triangulated with the two known poses
(``cv2.triangulatePoints``) and kept when it lies in front of both cameras, reprojects within
``max_reprojection_px`` in both, and the rays meet at more than ``min_parallax_deg`` (points
near the focus of expansion of forward motion fail this and stay invalid). With neighbours on
both sides a point must be seen in both pairs and the two depths must agree within
``max_disagreement`` (multi-view consistency); the mean is kept. Rectified SGBM is not used
because forward motion, the common case for a driving camera, puts the epipole inside the
image where rectification breaks down.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

__all__ = ["PosedDepthOptions", "posed_depth_points"]


@dataclass(frozen=True)
class PosedDepthOptions:
    """Thresholds of the sparse tracker :func:`posed_depth_points`."""

    corners: int = 2000
    max_fb_error_px: float = 0.5
    max_reprojection_px: float = 1.0
    min_parallax_deg: float = 1.0
    max_disagreement: float = 0.1


def _undistort(points: NDArray[np.float32], camera: Camera) -> NDArray[np.float64]:
    """Pixels in the camera's ideal pinhole (NaN where the model has no forward ray)."""
    pixels, ok = camera.ideal_pixels(points.reshape(-1, 2))
    pixels[~ok] = np.nan
    return pixels


def _track(a: NDArray[np.uint8], b: NDArray[np.uint8], points: NDArray[np.float32],
           max_fb: float) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    params = {"winSize": (21, 21), "maxLevel": 3,
              "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    forward, ok_f, _ = cv2.calcOpticalFlowPyrLK(a, b, points, None, **params)
    back, ok_b, _ = cv2.calcOpticalFlowPyrLK(b, a, forward, None, **params)
    error = np.linalg.norm(back - points, axis=-1).ravel()
    return forward, (ok_f.ravel() == 1) & (ok_b.ravel() == 1) & (error < max_fb)


def _triangulated_depth(pa: NDArray[np.float64], pb: NDArray[np.float64],
                        T_b_a: NDArray[np.float64], K: NDArray[np.float64],
                        options: PosedDepthOptions) -> NDArray[np.float64]:
    """z in camera a of each correspondence, NaN where a check fails."""
    P_a = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P_b = K @ T_b_a[:3]
    X = cv2.triangulatePoints(P_a, P_b, pa.T, pb.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (X[:3] / X[3]).T
    Xb = X @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ra = (X[:, :2] / X[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        rb = (Xb[:, :2] / Xb[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    centre_b = -T_b_a[:3, :3].T @ T_b_a[:3, 3]  # camera b's centre in frame a
    ray_a, ray_b = X, X - centre_b
    cos = np.einsum("ij,ij->i", ray_a, ray_b) / (
        np.linalg.norm(ray_a, axis=1) * np.linalg.norm(ray_b, axis=1))
    parallax = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    ok = ((z > 0) & (Xb[:, 2] > 0)
          & (np.linalg.norm(ra - pa, axis=1) < options.max_reprojection_px)
          & (np.linalg.norm(rb - pb, axis=1) < options.max_reprojection_px)
          & (parallax > options.min_parallax_deg))
    return np.where(ok, z, np.nan)


def posed_depth_points(image: NDArray[np.uint8], T_world_cam: NDArray[np.float64],
                       neighbours: list[tuple[NDArray[np.uint8], NDArray[np.float64]]],
                       camera: Camera, options: PosedDepthOptions = PosedDepthOptions()
                       ) -> NDArray[np.float64]:
    """3-D points (M, 3) in the frame's camera, from its neighbours (grey image, pose)."""
    corners = cv2.goodFeaturesToTrack(image, options.corners, 0.005, 4)
    if corners is None or not neighbours:
        return np.zeros((0, 3))
    corners = corners.astype(np.float32)
    pa = _undistort(corners, camera)
    K = camera.K
    estimates = []
    for other, T_world_other in neighbours:
        tracked, ok = _track(image, other, corners, options.max_fb_error_px)
        T_b_a = np.linalg.inv(T_world_other) @ T_world_cam
        z = _triangulated_depth(pa, _undistort(tracked, camera), T_b_a, K, options)
        estimates.append(np.where(ok, z, np.nan))
    z = np.asarray(estimates)
    if len(z) == 1:
        depth = z[0]
    else:
        seen = np.isfinite(z).all(axis=0)
        mean = np.where(seen, z.mean(axis=0), np.nan)
        spread = np.where(seen, z.max(axis=0) - z.min(axis=0), np.inf)
        depth = np.where(spread <= options.max_disagreement * mean, mean, np.nan)
    keep = np.isfinite(depth)
    rays = np.column_stack([(pa[keep] - [K[0, 2], K[1, 2]]) / [K[0, 0], K[1, 1]],
                            np.ones(keep.sum())])
    return rays * depth[keep, None]
