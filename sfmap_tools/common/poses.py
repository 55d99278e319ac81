"""Map poses moved between world frames: re-based from one ENU datum to another (exactly,
through ECEF), and a frame given a new pose with its covariance carried along. Shared by the
tools that copy frames between maps (merge, tiles, query, georef); and a source's
translation-and-quaternion row checked into a pose (the importers)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Datum, Frame
from sfmap_format.geodesy import rebase_enu
from sfmap_format.pose import is_rotation_matrix, pose_matrix, pose_parts

__all__ = ["checked_pose", "moved_frame", "rebased_poses"]

Array = NDArray[np.float64]


def rebased_poses(T_world_cam: Array, source: Datum, target: Datum) -> Array:
    """Camera-to-world poses ``(N, 4, 4)`` of a map in ``source``'s world frame, expressed in
    ``target``'s (exactly, through ECEF); unchanged when the two frames are the same or the
    target is local."""
    if not target.is_geodetic or (source.origin == target.origin and source.crs == target.crs):
        return T_world_cam
    t, R = rebase_enu(T_world_cam[:, :3, 3], T_world_cam[:, :3, :3], source.origin,
                      target.origin, source.crs, target.crs)
    out = np.array(T_world_cam, np.float64)
    out[:, :3, 3], out[:, :3, :3] = t, R
    return out


def moved_frame(frame: Frame, T_world_cam: Array, scale: float = 1.0) -> Frame:
    """``frame`` with a new pose; its covariance follows the rotation (and position scale)."""
    t, q = pose_parts(T_world_cam)
    covariance = frame.pose_covariance
    if covariance is not None:
        change = T_world_cam[:3, :3] @ frame.T_world_cam[:3, :3].T
        J = np.zeros((6, 6))
        J[:3, :3], J[3:, 3:] = scale * change, change
        covariance = J @ covariance @ J.T
        covariance = 0.5 * (covariance + covariance.T)
    return replace(frame, t_world_cam=t, q_world_cam=q, pose_covariance=covariance)


def checked_pose(t: NDArray[np.floating], q_wxyz: NDArray[np.floating]) -> Array:
    """The 4x4 pose of a translation and a (w, x, y, z) quaternion, normalised; ``ValueError``
    saying why when they are not finite or the quaternion is more than 1 % from unit norm (a
    row that is not a pose, not one to be silently rescaled)."""
    t, q = np.asarray(t, np.float64), np.asarray(q_wxyz, np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(t).all() or not np.isfinite(norm):
        raise ValueError("pose not finite")
    if not 0.99 < norm < 1.01:
        raise ValueError(f"not a unit quaternion (norm {norm:.4f})")
    T = pose_matrix(t, q / norm)
    if not is_rotation_matrix(T[:3, :3], 1e-6):
        raise ValueError("rotation is not orthonormal")
    return T
