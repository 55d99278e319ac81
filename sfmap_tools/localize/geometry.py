"""Fine localization geometry: lifting map keypoints to 3-D with the frame's depth grid, and
single-frame PnP (local features and matching are in :mod:`sfmap_tools.describe.features`).

Lifting: a map keypoint's ray (its camera model unprojected) meets the depth grid at
``K_grid r``; the depth is the bilinear mean of the four surrounding cells, all of which must
be valid and within ``max_depth_ratio`` of each other (no interpolation across depth edges).
PnP: ``cv2.solvePnPRansac`` (SQPnP minimal solver inside RANSAC), then Levenberg-Marquardt
refinement on the inliers, re-selected under the refined pose for up to three rounds; or, as a
peer for comparison, pycolmap's LO-RANSAC P3P with non-linear refinement
(``solver="pycolmap"``, needs the optional pycolmap package).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

from ..depth.grids import pixel_rays

__all__ = ["PNP_SOLVERS", "PnPResult", "lift", "solve_pnp"]

Array = NDArray[np.float64]


def lift(points: NDArray[np.float32], camera: Camera, depth_m: NDArray[np.floating],
         grid: Camera, max_depth_ratio: float = 1.1,
         sigma: NDArray[np.floating] | None = None) -> tuple[Array, NDArray[np.bool_], Array]:
    """3-D points (M, 3) in the map camera for image keypoints, which could be lifted, and
    the relative depth sigma of each (the largest of the cells it is interpolated from; NaN
    where ``sigma``, the grid's per-cell sigmas, is not given or unknown).

    A keypoint's depth is interpolated bilinearly from the four cells around it when all are
    valid, and only when they agree within ``max_depth_ratio`` (not across a depth edge);
    when some of the four are invalid, it is the depth of the cell it falls in, if that one is
    valid (sparse grids: triangulated features, SfM points)."""
    rays = pixel_rays(points, camera)
    forward = np.isfinite(rays).all(axis=1)
    (gx, gy), (gcx, gcy) = grid.focal, grid.principal_point
    u = np.where(forward, rays[:, 0] * gx + gcx, -1.0)
    v = np.where(forward, rays[:, 1] * gy + gcy, -1.0)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < grid.width) & (v0 + 1 < grid.height)
    u0c, v0c = np.clip(u0, 0, grid.width - 2), np.clip(v0, 0, grid.height - 2)
    d = np.asarray(depth_m, np.float64)
    corners = np.stack([d[v0c, u0c], d[v0c, u0c + 1], d[v0c + 1, u0c], d[v0c + 1, u0c + 1]])
    complete = inside & np.all(np.isfinite(corners) & (corners > 0), axis=0)
    valid = complete.copy()
    filled = np.where(np.isfinite(corners), corners, 0.0)
    valid &= filled.max(axis=0) <= max_depth_ratio * filled.min(axis=0)
    fu, fv = u - u0c, v - v0c
    weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])
    z = np.where(valid, (np.nan_to_num(corners) * weights).sum(axis=0), np.nan)
    ur, vr = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    in_grid = forward & (ur >= 0) & (vr >= 0) & (ur < grid.width) & (vr < grid.height)
    ur, vr = np.clip(ur, 0, grid.width - 1), np.clip(vr, 0, grid.height - 1)
    own = d[vr, ur]
    with np.errstate(invalid="ignore"):
        alone = ~complete & in_grid & np.isfinite(own) & (own > 0)
    z = np.where(alone, own, z)
    spread = np.full(len(z), np.nan)
    if sigma is not None:
        s = np.asarray(sigma, np.float64)
        cells = np.stack([s[v0c, u0c], s[v0c, u0c + 1], s[v0c + 1, u0c], s[v0c + 1, u0c + 1]])
        with np.errstate(invalid="ignore"):
            spread = np.where(valid & np.isfinite(cells).all(axis=0), cells.max(axis=0), np.nan)
        spread = np.where(alone, s[vr, ur], spread)
    return np.column_stack([rays * z[:, None], z]), valid | alone, spread


@dataclass(frozen=True)
class PnPResult:
    T_world_cam: Array | None
    inliers: NDArray[np.intp]       # indices into the correspondences
    reprojection_px: float
    #: RANSAC's largest consensus, also when it fell short of ``min_inliers`` (0: not run).
    consensus: int = 0


#: ``usac``: OpenCV's USAC (MSAC scoring, inner local optimisation, adaptive stop);
#: ``opencv``: its classic RANSAC with SQPnP samples (it runs every iteration when a frame
#: does not match; the default before issue 30); ``pycolmap``: the peer (optional package).
PNP_SOLVERS = ("usac", "opencv", "pycolmap")
#: Local optimisation after RANSAC: rounds of LM refinement and inlier re-selection.
REFINE_ROUNDS = 3


def solve_pnp(world: Array, pixels: NDArray[np.floating], camera: Camera,
              min_inliers: int = 15, threshold_px: float = 3.0, solver: str = "usac",
              iterations: int = 1000) -> PnPResult:
    """Camera-to-world pose from 3-D/2-D correspondences, or None below ``min_inliers``.
    ``pixels`` are ideal pinhole pixels of ``camera`` (distortion removed beforehand with
    :meth:`Camera.ideal_pixels`, so every camera model solves the same way).
    ``iterations`` caps OpenCV's RANSAC: a frame that does not match runs all of them."""
    if camera.is_distorted:
        raise ValueError(f"camera {camera.camera_id} is {camera.model}: solve_pnp takes ideal "
                         "pinhole pixels (Camera.ideal_pixels, Camera.ideal_pinhole)")
    if len(world) < max(min_inliers, 4):
        return PnPResult(None, np.zeros(0, np.intp), np.nan)
    if solver == "pycolmap":
        return _pnp_pycolmap(world, pixels, camera, min_inliers, threshold_px)
    kept = _distinct(world, pixels)
    if len(kept) < max(min_inliers, 4):
        return PnPResult(None, np.zeros(0, np.intp), np.nan)
    found = (_usac if solver == "usac" else _ransac)(world[kept], pixels[kept], camera,
                                                     iterations, threshold_px)
    if found is None or len(found[2]) < min_inliers:
        return PnPResult(None, np.zeros(0, np.intp), np.nan,
                         0 if found is None else len(found[2]))
    rvec, tvec, inliers = found[0], found[1], kept[found[2]]
    for _ in range(REFINE_ROUNDS):  # refine, then re-select inliers under the refined pose
        rvec, tvec = cv2.solvePnPRefineLM(world[inliers], pixels[inliers].astype(np.float64),
                                          camera.K, None, rvec, tvec)
        projected, _ = cv2.projectPoints(world[kept], rvec, tvec, camera.K, None)
        residual = np.linalg.norm(projected.reshape(-1, 2) - pixels[kept], axis=1)
        reselected = kept[residual < threshold_px]
        if len(reselected) < min_inliers or np.array_equal(reselected, inliers):
            break
        inliers = reselected
    error = _rms_reprojection(world[inliers], pixels[inliers], rvec, tvec, camera)
    R, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, (-R.T @ tvec).ravel()
    return PnPResult(T, inliers, error, len(inliers))


def _distinct(world: Array, pixels: NDArray[np.float32]) -> NDArray[np.intp]:
    """Indices of correspondences with distinct world points and distinct pixels (the first
    of each). SIFT reports one location once per dominant orientation, so the same map point
    or query pixel can appear several times; a RANSAC sample holding such a pair is
    degenerate (OpenCV's SQPnP then fails an assertion instead of rejecting the sample)."""
    _, first_world = np.unique(np.round(world, 6), axis=0, return_index=True)
    _, first_pixel = np.unique(np.round(pixels, 3), axis=0, return_index=True)
    return np.intersect1d(first_world, first_pixel)


def _ransac(world: Array, pixels: NDArray[np.float32], camera: Camera, iterations: int,
            threshold_px: float) -> tuple[Any, Any, NDArray[np.intp]] | None:
    """OpenCV's RANSAC PnP (SQPnP), retried with EPnP if SQPnP rejects a degenerate sample
    by an exception; ``(rvec, tvec, inliers)`` or None."""
    for flags in (cv2.SOLVEPNP_SQPNP, cv2.SOLVEPNP_EPNP):
        try:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                world.astype(np.float64), pixels.astype(np.float64), camera.K, None,
                iterationsCount=iterations, reprojectionError=threshold_px, confidence=0.999,
                flags=flags)
        except cv2.error:
            continue
        if not ok or inliers is None:
            return None
        return rvec, tvec, np.asarray(inliers, np.intp).ravel()
    return None


def _usac(world: Array, pixels: NDArray[np.float32], camera: Camera, iterations: int,
          threshold_px: float) -> tuple[Any, Any, NDArray[np.intp]] | None:
    """OpenCV's USAC absolute pose: MSAC scoring, inner local optimisation and a stop as
    soon as the confidence is reached; 6-10x faster than the classic RANSAC on the same
    correspondences and it keeps more inliers at low inlier ratios (RESULTS "Real time")."""
    params = cv2.UsacParams()
    params.sampler, params.score = cv2.SAMPLING_UNIFORM, cv2.SCORE_METHOD_MSAC
    params.loMethod, params.loIterations, params.loSampleSize = cv2.LOCAL_OPTIM_INNER_LO, 5, 12
    params.threshold, params.confidence, params.maxIterations = threshold_px, 0.999, iterations
    params.randomGeneratorState = 0
    # USAC also draws from the calling thread's OpenCV RNG: seeded, the same correspondences
    # give the same pose in every process and thread (a server's worker, the offline tool).
    cv2.setRNGSeed(0)
    try:
        ok, _, rvec, tvec, inliers = cv2.solvePnPRansac(
            world.astype(np.float64), pixels.astype(np.float64), camera.K, None, params=params)
    except cv2.error:
        return None
    if not ok or inliers is None:
        return None
    return rvec, tvec, np.asarray(inliers, np.intp).ravel()


def _pnp_pycolmap(world: Array, pixels: NDArray[np.float32], camera: Camera,
                  min_inliers: int, threshold_px: float) -> PnPResult:
    """pycolmap's estimate_and_refine_absolute_pose on the same correspondences."""
    import pycolmap

    colmap_camera = pycolmap.Camera(model=camera.model, width=camera.width,
                                    height=camera.height, params=list(camera.params))
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = threshold_px
    answer = pycolmap.estimate_and_refine_absolute_pose(
        pixels.astype(np.float64), world.astype(np.float64), colmap_camera, options)
    if answer is None or int(answer["num_inliers"]) < min_inliers:
        return PnPResult(None, np.zeros(0, np.intp), np.nan)
    inliers = np.flatnonzero(np.asarray(answer["inlier_mask"]))
    cam_from_world = np.asarray(answer["cam_from_world"].matrix())
    R, t = cam_from_world[:, :3], cam_from_world[:, 3]
    rvec = np.asarray(cv2.Rodrigues(R)[0], np.float64)
    error = _rms_reprojection(world[inliers], pixels[inliers], rvec, t, camera)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, -R.T @ t
    return PnPResult(T, inliers, error, len(inliers))


def _rms_reprojection(world: Array, pixels: NDArray[np.float32], rvec: Array, tvec: Array,
                      camera: Camera) -> float:
    projected, _ = cv2.projectPoints(world, rvec, tvec, camera.K, None)
    return float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - pixels) ** 2, axis=1))))
