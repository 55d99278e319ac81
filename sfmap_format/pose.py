"""Rigid-pose helpers in the sfmap conventions.

Conventions (spec POSE): a pose ``T_world_cam`` maps camera coordinates to world coordinates,
``X_world = R @ X_cam + t``. Quaternions are Hamilton, ordered ``(w, x, y, z)``, unit norm.
Camera axes are OpenCV's (x right, y down, z forward). Everything is float64 and vectorised:
functions take ``(..., 4)`` quaternions, ``(..., 3, 3)`` rotations and ``(..., 4, 4)`` matrices.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "QUAT_NORM_TOLERANCE",
    "invert_pose",
    "is_rotation_matrix",
    "matrix_to_quat_wxyz",
    "pose_matrix",
    "pose_parts",
    "quat_wxyz_to_matrix",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz",
]

#: A stored quaternion whose norm differs from 1 by more than this breaks POSE-2.
QUAT_NORM_TOLERANCE = 1e-6

Array = NDArray[np.float64]


def quat_xyzw_to_wxyz(q: ArrayLike) -> Array:
    """Reorder ``(x, y, z, w)`` quaternions (ROS, TUM, scipy) to sfmap's ``(w, x, y, z)``."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_wxyz_to_xyzw(q: ArrayLike) -> Array:
    """Reorder sfmap ``(w, x, y, z)`` quaternions to ``(x, y, z, w)``."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def quat_wxyz_to_matrix(q: ArrayLike) -> Array:
    """Rotation matrices ``(..., 3, 3)`` from unit ``(w, x, y, z)`` quaternions."""
    from scipy.spatial.transform import Rotation  # here: scipy costs 0.2 s of every start

    q = np.asarray(q, dtype=np.float64)
    flat = quat_wxyz_to_xyzw(q.reshape(-1, 4))
    return Rotation.from_quat(flat).as_matrix().reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat_wxyz(rotation: ArrayLike) -> Array:
    """Unit ``(w, x, y, z)`` quaternions with ``w >= 0`` from rotation matrices ``(..., 3, 3)``."""
    from scipy.spatial.transform import Rotation

    rotation = np.asarray(rotation, dtype=np.float64)
    flat = Rotation.from_matrix(rotation.reshape(-1, 3, 3)).as_quat()
    q = quat_xyzw_to_wxyz(flat)
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(rotation.shape[:-2] + (4,))


def pose_matrix(t: ArrayLike, q_wxyz: ArrayLike) -> Array:
    """4x4 homogeneous matrices from translations ``(..., 3)`` and quaternions ``(..., 4)``."""
    t = np.asarray(t, dtype=np.float64)
    rotation = quat_wxyz_to_matrix(q_wxyz)
    out = np.zeros(t.shape[:-1] + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def pose_parts(matrix: ArrayLike) -> tuple[Array, Array]:
    """Split 4x4 (or 3x4) matrices into translations and ``(w, x, y, z)`` quaternions."""
    matrix = np.asarray(matrix, dtype=np.float64)
    return matrix[..., :3, 3].copy(), matrix_to_quat_wxyz(matrix[..., :3, :3])


def invert_pose(matrix: ArrayLike) -> Array:
    """Inverse of rigid 4x4 transforms, using ``R^T`` rather than a general inverse."""
    matrix = np.asarray(matrix, dtype=np.float64)
    rotation_t = np.swapaxes(matrix[..., :3, :3], -1, -2)
    out = np.zeros_like(matrix)
    out[..., :3, :3] = rotation_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rotation_t, matrix[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def is_rotation_matrix(rotation: ArrayLike, tolerance: float = 1e-6) -> NDArray[np.bool_]:
    """True where ``R^T R = I`` within ``tolerance`` and ``det R = +1``."""
    rotation = np.asarray(rotation, dtype=np.float64)
    gram = np.swapaxes(rotation, -1, -2) @ rotation
    orthonormal = np.all(np.abs(gram - np.eye(3)) <= tolerance, axis=(-1, -2))
    return orthonormal & (np.abs(np.linalg.det(rotation) - 1.0) <= tolerance * 10)
