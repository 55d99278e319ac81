"""Multi-frame factor graph over the last N query poses (SF-Loc's fine stage).

Variables: each window frame's camera-to-world pose (rotation vector, translation) and, per
map landmark, a log-depth correction ``delta`` (the landmark is the map frame's lifted point
scaled by ``exp(delta)`` along its ray). Factors, all whitened:

- reprojection of every landmark into the query frame that matched it (sigma ``pixel_sigma``);
- relative pose between consecutive window frames from the query odometry (translation sigma
  ``odometry_sigma`` x distance + 5 cm, rotation 0.5 degrees);
- a prior ``delta / sigma`` on every landmark: the map cell's relative depth sigma where the
  map stores one (DEPTH-5; at least ``MIN_DEPTH_SIGMA``), else ``depth_sigma``.

Solved with ``scipy.optimize.least_squares`` (trust region, analytic sparse Jacobian with the
SO(3) right Jacobian for rotation columns, Cauchy loss on the whitened residuals, so outlier
matches lose their weight). The
covariance of the newest pose comes from the normal equations at the solution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import csc_matrix, csr_matrix, identity
from scipy.sparse.linalg import spsolve
from scipy.spatial.transform import Rotation

from sfmap_format import Camera

__all__ = ["PIXEL_SIGMA", "WindowFrame", "optimise_window"]

#: Reprojection sigma of a matched keypoint, pixels of the image it was found in.
PIXEL_SIGMA = 1.5

Array = NDArray[np.float64]
#: Smallest relative depth sigma a landmark prior takes (see optimise_window).
MIN_DEPTH_SIGMA = 0.02


@dataclass
class WindowFrame:
    T_world_cam: Array          # initial estimate (PnP, or odometry-propagated)
    odometry: Array | None      # camera-to-odometry pose, for relative factors
    camera: Camera
    pixels: NDArray[np.float32]  # (M, 2) query keypoints of the inlier matches
    map_points: Array           # (M, 3) lifted points in their map frame's camera
    map_poses: Array            # (M, 4, 4) T_world_map of each point's map frame
    depth_sigmas: Array | None = None  # (M,) relative depth sigma of each point (NaN unknown)


@dataclass(frozen=True)
class WindowSolution:
    poses: Array                # (N, 4, 4)
    covariance: Array           # 6x6 of the newest pose (translation, rotation), world frame
    converged: bool
    cost: float


def optimise_window(frames: list[WindowFrame], pixel_sigma: float = PIXEL_SIGMA,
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
    prior = np.concatenate([np.full(len(f.pixels), np.nan) if f.depth_sigmas is None
                            else f.depth_sigmas for f in frames]) if total else np.zeros(0)
    # floor: the sweep's sigma leaves out the map poses' own error
    prior = np.clip(np.where(np.isfinite(prior), prior, depth_sigma), MIN_DEPTH_SIGMA, 1.0)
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
        parts = [((np.column_stack([u, v]) - pixels) / pixel_sigma).ravel(), delta / prior]
        if pairs:
            a = np.array([p[0] for p in pairs])
            b = np.array([p[1] for p in pairs])
            r_err = (rel_R.inv() * rot[a].inv() * rot[b]).as_rotvec() / sigma_r
            t_err = (rot[a].inv().apply(t[b] - t[a]) - rel_t) / sigma_t[:, None]
            parts += [r_err.ravel(), t_err.ravel()]
        return np.concatenate(parts)

    a_idx = np.array([p[0] for p in pairs], np.intp)
    b_idx = np.array([p[1] for p in pairs], np.intp)
    fx, fy = K[:, 0, 0], K[:, 1, 1]

    def jacobian(x: Array) -> csr_matrix:
        """Analytic Jacobian; rotation columns through the right Jacobian of SO(3)."""
        rot, t, delta = unpack(x)
        R = rot.as_matrix()
        Jr = _right_jacobian(x[:6 * n].reshape(n, 6)[:, :3])
        scaled = local * np.exp(delta)[:, None]
        world = np.einsum("mij,mj->mi", map_R, scaled) + map_t
        Rt = np.swapaxes(R[owner], 1, 2)
        cam = np.einsum("mij,mj->mi", Rt, world - t[owner])
        z = np.where(np.abs(cam[:, 2]) < 1e-6, 1e-6, cam[:, 2])
        D = np.zeros((total, 2, 3))
        D[:, 0, 0], D[:, 0, 2] = fx / z, -fx * cam[:, 0] / z ** 2
        D[:, 1, 1], D[:, 1, 2] = fy / z, -fy * cam[:, 1] / z ** 2
        D /= pixel_sigma
        d_phi = D @ (_skew(cam) @ Jr[owner])                       # (M, 2, 3)
        d_t = D @ -Rt                                               # (M, 2, 3)
        d_delta = np.einsum("mij,mj->mi", D, np.einsum("mij,mj->mi", Rt,
                                                       np.einsum("mij,mj->mi", map_R, scaled)))
        rows, cols, vals = [], [], []
        reproj_rows = 2 * np.arange(total)[:, None] + np.arange(2)[None]   # (M, 2)
        for block, offset in ((d_phi, 0), (d_t, 3)):
            rows.append(np.repeat(reproj_rows[:, :, None], 3, axis=2).ravel())
            cols.append((6 * owner[:, None, None] + offset + np.arange(3)[None, None]
                         + np.zeros((1, 2, 1), np.intp)).ravel())
            vals.append(block.ravel())
        rows.append(reproj_rows.ravel())
        cols.append(np.repeat(6 * n + np.arange(total), 2))
        vals.append(d_delta.ravel())
        base = 2 * total
        rows.append(base + np.arange(total))
        cols.append(6 * n + np.arange(total))
        vals.append(1.0 / prior)
        base += total
        if pairs:
            P = len(pairs)
            Ra = R[a_idx]
            Rb_t_Ra = np.swapaxes(R[b_idx], 1, 2) @ Ra
            local_t = np.einsum("pji,pj->pi", Ra, t[b_idx] - t[a_idx])  # R_a^T (t_b - t_a)
            # d Log(E) = J_r^-1(Log E) (E-side perturbation), E = Rrel^T R_a^T R_b.
            error = (rel_R.inv() * rot[a_idx].inv() * rot[b_idx]).as_rotvec()
            Jinv = _inverse_right_jacobian(error)
            blocks = [  # (row offset, column frame, column offset, (P, 3, 3) values)
                (0, a_idx, 0, -(Jinv @ Rb_t_Ra @ Jr[a_idx]) / sigma_r),
                (0, b_idx, 0, (Jinv @ Jr[b_idx]) / sigma_r),
                (3 * P, a_idx, 0, (_skew(local_t) @ Jr[a_idx]) / sigma_t[:, None, None]),
                (3 * P, a_idx, 3, -np.swapaxes(Ra, 1, 2) / sigma_t[:, None, None]),
                (3 * P, b_idx, 3, np.swapaxes(Ra, 1, 2) / sigma_t[:, None, None]),
            ]
            for row_offset, frame, col_offset, block in blocks:
                r = base + row_offset + 3 * np.arange(P)[:, None, None] + \
                    np.arange(3)[None, :, None]
                c = 6 * frame[:, None, None] + col_offset + np.arange(3)[None, None, :]
                rows.append(np.broadcast_to(r, block.shape).ravel())
                cols.append(np.broadcast_to(c, block.shape).ravel())
                vals.append(block.ravel())
            base += 6 * P
        return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(base, 6 * n + total))

    x0 = np.concatenate([
        np.concatenate([Rotation.from_matrix(f.T_world_cam[:3, :3]).as_rotvec(),
                        f.T_world_cam[:3, 3]]) for f in frames] + [np.zeros(total)])
    # LSMR's default tolerances leave each trust-region step inexact, and with the evaluation
    # cap the poses of frames held only by odometry then depended on 1-ulp differences
    # (centimetres between a serve worker and the offline tool on identical input).
    solution = least_squares(residuals, x0, jac=jacobian, method="trf", loss="cauchy",
                             f_scale=1.0, max_nfev=max_evaluations, x_scale="jac",
                             tr_solver="lsmr", tr_options={"atol": 1e-12, "btol": 1e-12})
    rot, t, _ = unpack(solution.x)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = rot.as_matrix(), t
    # Hitting the evaluation budget (status 0) still leaves a usable, improved estimate; only
    # a failed solve (status -1) counts as not converged.
    return WindowSolution(poses, _newest_covariance(solution.jac, n), solution.status >= 0,
                          float(solution.cost))


def _skew(v: Array) -> Array:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _right_jacobian(phi: Array) -> Array:
    """SO(3) right Jacobians (N, 3, 3): ``exp(phi + d) ~ exp(phi) exp(J_r(phi) d)``."""
    theta = np.linalg.norm(phi, axis=1)[:, None, None]
    W = _skew(phi)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5, (1 - np.cos(safe)) / safe ** 2)
    b = np.where(small, 1.0 / 6.0, (safe - np.sin(safe)) / safe ** 3)
    return np.eye(3)[None] - a * W + b * (W @ W)


def _inverse_right_jacobian(phi: Array) -> Array:
    """Inverses of the SO(3) right Jacobians (N, 3, 3)."""
    theta = np.linalg.norm(phi, axis=1)[:, None, None]
    W = _skew(phi)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    c = np.where(small, 1.0 / 12.0,
                 1 / safe ** 2 - (1 + np.cos(safe)) / (2 * safe * np.sin(safe)))
    return np.eye(3)[None] + 0.5 * W + c * (W @ W)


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
