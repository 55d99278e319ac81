"""The sparse scene points that bound a plane sweep's depth range where a source has no 3-D
points of its own (``sfmap build --depth posed``, ``sfmap densify``), and fill the depth
cells the sweep leaves empty.

Two ways to find correspondences with the neighbours given, both checked against the known
poses rather than a fitted model:

- :func:`posed_depth_points` (sequences): a frame's corners (``cv2.goodFeaturesToTrack``)
  tracked with pyramidal Lucas-Kanade into each neighbour and back again; a track whose
  forward-backward error exceeds ``max_fb_error_px`` is dropped. Rectified SGBM is not used
  because forward motion, the common case for a driving camera, puts the epipole inside the
  image where rectification breaks down.
- :func:`matched_depth_points` (photo sets, wide baselines where tracking fails): SIFT
  features matched with Lowe's ratio test.

Each correspondence is triangulated with the two poses (``cv2.triangulatePoints``) and kept
when it lies in front of both cameras, reprojects within the pixel limit in both (for
matches this is the epipolar check of the known relative pose) and the rays meet at more than
``min_parallax_deg`` (points near the focus of expansion of forward motion fail this and stay
invalid). A tracked corner must be seen from both neighbours (when there are two); a matched
feature from one, its ratio test and the reprojection check standing for the second view
that wide baselines rarely give. Depths of a point seen from two or more neighbours must
agree within ``max_disagreement`` (multi-view consistency); the median is kept. Each point's
relative sigma is the pixel noise over the focal length and its widest parallax (two-view
triangulation: ``dz / z ~ sigma_px / (f * parallax)``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

from .grids import DepthSamples

__all__ = ["FrameFeatures", "PosedDepthOptions", "matched_depth_points", "posed_depth_points",
           "sift_features"]


@dataclass(frozen=True)
class PosedDepthOptions:
    """Thresholds of the sparse trackers :func:`posed_depth_points` and
    :func:`matched_depth_points`."""

    corners: int = 2000
    max_fb_error_px: float = 0.5
    max_reprojection_px: float = 1.0
    min_parallax_deg: float = 1.0
    max_disagreement: float = 0.1
    #: Matching: SIFT features per image, detected with the longer side at most this many
    #: pixels; Lowe's ratio; reprojection limit in those pixels.
    features: int = 4000
    match_side: int = 1024
    ratio: float = 0.8
    max_match_reprojection_px: float = 2.0
    #: Pixel noise of a correspondence, for the points' relative sigma.
    pixel_sigma: float = 0.5


@dataclass(frozen=True)
class FrameFeatures:
    """SIFT keypoints (M, 2, pixels of the full image) and descriptors (M, 128) of a frame,
    and how many full-image pixels one detection pixel spans."""

    pixels: NDArray[np.float32]
    descriptors: NDArray[np.float32]
    pixel_size: float


def sift_features(image: NDArray[np.uint8],
                  options: PosedDepthOptions = PosedDepthOptions()) -> FrameFeatures:
    """SIFT features of a grey image, detected at most ``options.match_side`` pixels wide."""
    scale = min(1.0, options.match_side / max(image.shape[:2]))
    small = image if scale == 1.0 else cv2.resize(image, None, fx=scale, fy=scale,
                                                  interpolation=cv2.INTER_AREA)
    keypoints, descriptors = cv2.SIFT.create(options.features).detectAndCompute(small, None)
    if descriptors is None or not keypoints:
        return FrameFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32),
                        1.0 / scale)
    pixels = ((np.array([k.pt for k in keypoints]) + 0.5) / scale - 0.5).astype(np.float32)
    return FrameFeatures(pixels, descriptors, 1.0 / scale)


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


def _triangulated(pa: NDArray[np.float64], pb: NDArray[np.float64], T_b_a: NDArray[np.float64],
                  K: NDArray[np.float64], max_px: float, min_parallax_deg: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """z in camera a of each correspondence (ideal pixels) and its parallax in degrees, NaN
    where a check fails."""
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
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.einsum("ij,ij->i", ray_a, ray_b) / (
            np.linalg.norm(ray_a, axis=1) * np.linalg.norm(ray_b, axis=1))
    parallax = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    with np.errstate(invalid="ignore"):
        ok = ((z > 0) & (Xb[:, 2] > 0)
              & (np.linalg.norm(ra - pa, axis=1) < max_px)
              & (np.linalg.norm(rb - pb, axis=1) < max_px)
              & (parallax > min_parallax_deg))
    return np.where(ok, z, np.nan), np.where(ok, parallax, np.nan)


def _fused(pa: NDArray[np.float64], z: NDArray[np.float64], parallax: NDArray[np.float64],
           camera: Camera, pixel_size: float, min_views: int, options: PosedDepthOptions
           ) -> DepthSamples:
    """The frame's points from per-neighbour depths ``z`` (N, M) of its pixels ``pa`` (M, 2,
    ideal) that at least ``min_views`` neighbours (at most all) saw, consistently."""
    seen = np.isfinite(z)
    count = seen.sum(axis=0)
    with warnings.catch_warnings():  # pixels no neighbour saw: all-NaN columns
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(z, axis=0)
        spread = np.nanmax(z, axis=0) - np.nanmin(z, axis=0)
        widest = np.nanmax(np.where(seen, parallax, np.nan), axis=0)
    keep = (count >= min(min_views, len(z))) & (spread <= options.max_disagreement * median)
    K = camera.K
    rays = np.column_stack([(pa[keep] - [K[0, 2], K[1, 2]]) / [K[0, 0], K[1, 1]],
                            np.ones(keep.sum())])
    sigma = options.pixel_sigma * pixel_size / (K[0, 0] * np.radians(widest[keep]))
    return DepthSamples(points=rays * median[keep, None], sigma=sigma)


def _no_points() -> DepthSamples:
    return DepthSamples(points=np.zeros((0, 3)), sigma=np.zeros(0))


def posed_depth_points(image: NDArray[np.uint8], T_world_cam: NDArray[np.float64],
                       neighbours: list[tuple[NDArray[np.uint8], NDArray[np.float64]]],
                       camera: Camera, options: PosedDepthOptions = PosedDepthOptions()
                       ) -> DepthSamples:
    """The frame's corners tracked into its neighbours (grey image, pose), triangulated: the
    points (M, 3) in its camera with their relative sigmas."""
    corners = cv2.goodFeaturesToTrack(image, options.corners, 0.005, 4)
    if corners is None or not neighbours:
        return _no_points()
    corners = corners.astype(np.float32)
    pa = _undistort(corners, camera)
    z, parallax = [], []
    for other, T_world_other in neighbours:
        tracked, ok = _track(image, other, corners, options.max_fb_error_px)
        T_b_a = np.linalg.inv(T_world_other) @ T_world_cam
        depth, angle = _triangulated(pa, _undistort(tracked, camera), T_b_a, camera.K,
                                     options.max_reprojection_px, options.min_parallax_deg)
        z.append(np.where(ok, depth, np.nan))
        parallax.append(angle)
    return _fused(pa, np.asarray(z), np.asarray(parallax), camera, 1.0, 2, options)


def matched_depth_points(features: FrameFeatures, T_world_cam: NDArray[np.float64],
                         neighbours: list[tuple[FrameFeatures, NDArray[np.float64], Camera]],
                         camera: Camera, options: PosedDepthOptions = PosedDepthOptions()
                         ) -> DepthSamples:
    """The frame's SIFT features matched with its neighbours' (features, pose, camera),
    triangulated: the points (M, 3) in its camera with their relative sigmas."""
    if len(features.pixels) < 2 or not neighbours:
        return _no_points()
    pa = _undistort(features.pixels, camera)
    K = camera.K
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    z = np.full((len(neighbours), len(pa)), np.nan)
    parallax = np.full_like(z, np.nan)
    for n, (other, T_world_other, other_camera) in enumerate(neighbours):
        if len(other.pixels) < 2:
            continue
        pairs = [m for m in matcher.knnMatch(features.descriptors, other.descriptors, k=2)
                 if len(m) == 2 and m[0].distance < options.ratio * m[1].distance]
        if not pairs:
            continue
        ia = np.array([m[0].queryIdx for m in pairs])
        ib = np.array([m[0].trainIdx for m in pairs])
        # the other camera's pixels in this camera's pinhole (one K for the triangulation)
        rays = other_camera.normalised_rays(other.pixels[ib].astype(np.float64))
        pb = rays * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        T_b_a = np.linalg.inv(T_world_other) @ T_world_cam
        z[n, ia], parallax[n, ia] = _triangulated(
            pa[ia], pb, T_b_a, K, options.max_match_reprojection_px * features.pixel_size,
            options.min_parallax_deg)
    return _fused(pa, z, parallax, camera, features.pixel_size, 1, options)
