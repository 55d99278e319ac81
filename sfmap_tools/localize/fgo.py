"""Multi-frame factor graph over the last N query poses (SF-Loc's fine stage).

Variables: each window frame's camera-to-world pose (rotation vector, translation) and, per
map landmark, a log-depth correction ``delta`` (the landmark is the map frame's lifted point
scaled by ``exp(delta)`` along its ray). Factors, all whitened:

- reprojection of every landmark into the query frame that matched it (sigma ``pixel_sigma``);
- relative pose between consecutive window frames from the query odometry (translation sigma
  ``odometry_sigma`` x distance + 5 cm, rotation 0.5 degrees);
- a prior ``delta / depth_sigma`` on every landmark (the map depth's relative uncertainty).

Solved with ``scipy.optimize.least_squares`` (trust region, sparse Jacobian from the factor
structure, Cauchy loss on the whitened residuals, so outlier matches lose their weight). The
covariance of the newest pose comes from the normal equations at the solution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csc_matrix, identity
from scipy.sparse.linalg import spsolve
from scipy.spatial.transform import Rotation

from sfmap_format import Camera

__all__ = ["WindowFrame", "optimise_window"]

Array = NDArray[np.float64]


@dataclass
class WindowFrame:
    T_world_cam: Array          # initial estimate (PnP, or odometry-propagated)
    odometry: Array | None      # camera-to-odometry pose, for relative factors
    camera: Camera
    pixels: NDArray[np.float32]  # (M, 2) query keypoints of the inlier matches
    map_points: Array           # (M, 3) lifted points in their map frame's camera
    map_poses: Array            # (M, 4, 4) T_world_map of each point's map frame


@dataclass(frozen=True)
class WindowSolution:
    poses: Array                # (N, 4, 4)
    covariance: Array           # 6x6 of the newest pose (translation, rotation), world frame
    converged: bool
    cost: float


def optimise_window(frames: list[WindowFrame], pixel_sigma: float = 1.5,
                    odometry_sigma: float = 0.02, depth_sigma: float = 0.05,
                    max_evaluations: int = 4) -> WindowSolution:
    """Refine the window's poses jointly (see the module docstring)."""
    n = len(frames)
    counts = [len(f.pixels) for f in frames]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    total = int(offsets[-1])
    owner = np.repeat(np.arange(n), counts)
    pixels = np.concatenate([f.pixels for f in frames]).astype(np.float64)
    local = np.concatenate([f.map_points for f in frames])
    map_R = np.concatenate([f.map_poses[:, :3, :3] for f in frames])
    map_t = np.concatenate([f.map_poses[:, :3, 3] for f in frames])
    K = np.stack([frames[k].camera.K for k in owner]) if total else np.zeros((0, 3, 3))
    pairs = [(k, k + 1) for k in range(n - 1)
             if frames[k].odometry is not None and frames[k + 1].odometry is not None]
    measured = [np.linalg.inv(frames[a].odometry) @ frames[b].odometry for a, b in pairs]
    steps = np.array([np.linalg.norm(m[:3, 3]) for m in measured])
    sigma_t = odometry_sigma * steps + 0.05
    sigma_r = np.radians(0.5)
    rel_R = Rotation.from_matrix(np.array([m[:3, :3] for m in measured])) if pairs else None
    rel_t = np.array([m[:3, 3] for m in measured]).reshape(-1, 3)

    def unpack(x: Array) -> tuple[Rotation, Array, Array]:
        poses = x[:6 * n].reshape(n, 6)
        return Rotation.from_rotvec(poses[:, :3]), poses[:, 3:], x[6 * n:]

    def residuals(x: Array) -> Array:
        rot, t, delta = unpack(x)
        world = np.einsum("mij,mj->mi", map_R, local * np.exp(delta)[:, None]) + map_t
        cam = rot[owner].inv().apply(world - t[owner])
        z = np.where(np.abs(cam[:, 2]) < 1e-6, 1e-6, cam[:, 2])
        u = K[:, 0, 0] * cam[:, 0] / z + K[:, 0, 2]
        v = K[:, 1, 1] * cam[:, 1] / z + K[:, 1, 2]
        parts = [((np.column_stack([u, v]) - pixels) / pixel_sigma).ravel(), delta / depth_sigma]
        if pairs:
            a = np.array([p[0] for p in pairs])
            b = np.array([p[1] for p in pairs])
            r_err = (rel_R.inv() * rot[a].inv() * rot[b]).as_rotvec() / sigma_r
            t_err = (rot[a].inv().apply(t[b] - t[a]) - rel_t) / sigma_t[:, None]
            parts += [r_err.ravel(), t_err.ravel()]
        return np.concatenate(parts)

    sparsity = _sparsity(n, total, owner, pairs)
    x0 = np.concatenate([
        np.concatenate([Rotation.from_matrix(f.T_world_cam[:3, :3]).as_rotvec(),
                        f.T_world_cam[:3, 3]]) for f in frames] + [np.zeros(total)])
    solution = least_squares(residuals, x0, jac_sparsity=sparsity, method="trf",
                             loss="cauchy", f_scale=1.0, max_nfev=max_evaluations,
                             x_scale="jac")
    rot, t, _ = unpack(solution.x)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = rot.as_matrix(), t
    # Hitting the evaluation budget (status 0) still leaves a usable, improved estimate; only
    # a failed solve (status -1) counts as not converged.
    return WindowSolution(poses, _newest_covariance(solution.jac, n), solution.status >= 0,
                          float(solution.cost))


def _sparsity(n: int, total: int, owner: NDArray[np.intp], pairs: list[tuple[int, int]]
              ) -> csc_matrix:
    rows, cols = [], []
    for m in range(total):
        for r in (2 * m, 2 * m + 1):
            rows += [r] * 7
            cols += [*range(6 * owner[m], 6 * owner[m] + 6), 6 * n + m]
    base = 2 * total
    rows += list(range(base, base + total))
    cols += list(range(6 * n, 6 * n + total))
    base += total
    for block in range(2):  # rotation rows, then translation rows
        for p, (a, b) in enumerate(pairs):
            for r in range(base + 3 * (block * len(pairs) + p), base + 3 * (block * len(pairs)
                                                                           + p) + 3):
                rows += [r] * 12
                cols += [*range(6 * a, 6 * a + 6), *range(6 * b, 6 * b + 6)]
    size = base + 6 * len(pairs)
    return coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(size, 6 * n + total)).tocsc()


def _newest_covariance(jac: Array, n: int) -> Array:
    """6x6 covariance (translation, rotation) of the last pose from ``(J^T J)^-1``."""
    J = csc_matrix(jac)
    H = (J.T @ J).tocsc()
    H = H + 1e-9 * identity(H.shape[0], format="csc")
    unit = np.zeros((H.shape[0], 6))
    unit[6 * (n - 1):6 * n] = np.eye(6)
    block = np.asarray(spsolve(H, unit))[6 * (n - 1):6 * n]
    reorder = [3, 4, 5, 0, 1, 2]  # variables are (rotation, translation)
    block = block[np.ix_(reorder, reorder)]
    return 0.5 * (block + block.T)
