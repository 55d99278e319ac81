"""Fine localization pieces: local features and matching, lifting map keypoints to 3-D with the
frame's depth grid, and single-frame PnP.

Features: OpenCV SIFT (the no-model fallback; ONNX feature models plug in with the same
``Features`` shape), matched with Lowe's ratio test and a mutual-nearest-neighbour check on
one distance matrix.
Lifting: a map keypoint's ray ``K_img^-1 [u, v, 1]`` (undistorted) meets the depth grid at
``K_grid r``; the depth is the bilinear mean of the four surrounding cells, all of which must be
valid and within ``max_depth_ratio`` of each other (no interpolation across depth edges).
PnP: ``cv2.solvePnPRansac`` (SQPnP minimal solver inside RANSAC), then Levenberg-Marquardt
refinement on the inliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

from ..build.depth import pixel_rays

__all__ = ["Features", "PnPResult", "extract", "lift", "match", "solve_pnp"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Features:
    keypoints: NDArray[np.float32]    # (M, 2) pixels
    descriptors: NDArray[np.float32]  # (M, D)


def extract(image: NDArray[np.uint8], max_features: int = 2048) -> Features:
    """SIFT keypoints and descriptors of a grey or RGB image."""
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    keypoints, descriptors = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(gray, None)
    if descriptors is None:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
    return Features(np.array([k.pt for k in keypoints], np.float32), descriptors)


def match(a: Features, b: Features, ratio: float = 0.8) -> NDArray[np.intp]:
    """Index pairs (K, 2) of mutual nearest neighbours passing the ratio test.

    One squared-distance matrix (a BLAS product) serves both directions, instead of two
    brute-force matcher passes.
    """
    if len(a.descriptors) < 2 or len(b.descriptors) < 2:
        return np.zeros((0, 2), np.intp)
    da = np.asarray(a.descriptors, np.float32)
    db = np.asarray(b.descriptors, np.float32)
    d2 = (da ** 2).sum(1)[:, None] + (db ** 2).sum(1)[None] - 2.0 * (da @ db.T)
    np.maximum(d2, 0.0, out=d2)
    two = np.argpartition(d2, 1, axis=1)[:, :2]
    rows = np.arange(len(da))
    first, second = d2[rows, two[:, 0]], d2[rows, two[:, 1]]
    swap = second < first
    best = np.where(swap, two[:, 1], two[:, 0])
    nearest, runner_up = np.minimum(first, second), np.maximum(first, second)
    passes = nearest < (ratio ** 2) * runner_up
    mutual = np.argmin(d2, axis=0)[best] == rows
    keep = passes & mutual
    return np.column_stack([rows[keep], best[keep]]).astype(np.intp)


def lift(points: NDArray[np.float32], camera: Camera, depth_m: NDArray[np.floating],
         grid: Camera, max_depth_ratio: float = 1.1) -> tuple[Array, NDArray[np.bool_]]:
    """3-D points (M, 3) in the map camera for image keypoints, and which could be lifted."""
    rays = pixel_rays(points, camera)
    (gx, gy), (gcx, gcy) = grid.focal, grid.principal_point
    u = rays[:, 0] * gx + gcx
    v = rays[:, 1] * gy + gcy
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < grid.width) & (v0 + 1 < grid.height)
    u0c, v0c = np.clip(u0, 0, grid.width - 2), np.clip(v0, 0, grid.height - 2)
    d = np.asarray(depth_m, np.float64)
    corners = np.stack([d[v0c, u0c], d[v0c, u0c + 1], d[v0c + 1, u0c], d[v0c + 1, u0c + 1]])
    valid = inside & np.all(np.isfinite(corners) & (corners > 0), axis=0)
    filled = np.where(np.isfinite(corners), corners, 0.0)
    valid &= filled.max(axis=0) <= max_depth_ratio * filled.min(axis=0)
    fu, fv = u - u0c, v - v0c
    weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])
    z = np.where(valid, (np.nan_to_num(corners) * weights).sum(axis=0), np.nan)
    return np.column_stack([rays * z[:, None], z]), valid


@dataclass(frozen=True)
class PnPResult:
    T_world_cam: Array | None
    inliers: NDArray[np.intp]       # indices into the correspondences
    reprojection_px: float


def solve_pnp(world: Array, pixels: NDArray[np.float32], camera: Camera,
              min_inliers: int = 15, threshold_px: float = 3.0) -> PnPResult:
    """Camera-to-world pose from 3-D/2-D correspondences, or None below ``min_inliers``."""
    if len(world) < max(min_inliers, 4):
        return PnPResult(None, np.zeros(0, np.intp), np.nan)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        world.astype(np.float64), pixels.astype(np.float64), camera.K, camera.distortion,
        iterationsCount=1000, reprojectionError=threshold_px, confidence=0.999,
        flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inliers is None or len(inliers) < min_inliers:
        return PnPResult(None, np.zeros(0, np.intp), np.nan)
    inliers = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(world[inliers], pixels[inliers].astype(np.float64),
                                      camera.K, camera.distortion, rvec, tvec)
    projected, _ = cv2.projectPoints(world[inliers], rvec, tvec, camera.K, camera.distortion)
    error = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - pixels[inliers]) ** 2,
                                         axis=1))))
    R, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, (-R.T @ tvec).ravel()
    return PnPResult(T, inliers, error)
