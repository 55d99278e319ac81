"""Multi-frame factor graph over the last N query poses (SF-Loc's fine stage).

Variables: each window frame's camera-to-world pose (rotation vector, translation) and, per
map landmark, a log-depth correction ``delta`` (the landmark is the map frame's lifted point
scaled by ``exp(delta)`` along its ray). Factors, all whitened:

- reprojection of every landmark into the query frame that matched it (sigma ``pixel_sigma``);
- relative pose between consecutive window frames from the query odometry (translation sigma
  ``odometry_sigma`` x distance + 5 cm, rotation 0.5 degrees);
- a prior ``delta / sigma`` on every landmark: the map cell's relative depth sigma where the
  map stores one (DEPTH-5; at least ``MIN_DEPTH_SIGMA``), else ``depth_sigma``.

Solved by Levenberg-Marquardt with iteratively reweighted Cauchy weights on the whitened
residuals (outlier matches lose their weight) and an analytic Jacobian (the SO(3) right
Jacobian for rotation columns). Each landmark's depth touches only its owner's pose, so the
landmarks are eliminated by a Schur complement and every step solves a dense 6N x 6N system
(60 x 60 for a window of 10) instead of one with a column per landmark. The covariance of
the newest pose is its block of the inverse normal matrix at the solution.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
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
    total = sum(counts)
    owner = np.repeat(np.arange(n), counts)
    pixels = np.concatenate([f.pixels for f in frames]).astype(np.float64)
    local = np.concatenate([f.map_points for f in frames])
    map_R = np.concatenate([f.map_poses[:, :3, :3] for f in frames])
    map_t = np.concatenate([f.map_poses[:, :3, 3] for f in frames])
    prior = np.concatenate([np.full(len(f.pixels), np.nan) if f.depth_sigmas is None
                            else f.depth_sigmas for f in frames]) if total else np.zeros(0)
    # floor: the sweep's sigma leaves out the map poses' own error
    prior = np.clip(np.where(np.isfinite(prior), prior, depth_sigma), MIN_DEPTH_SIGMA, 1.0)
    K = np.stack([f.camera.K for f in frames])[owner]
    odometry_of = {k: f.odometry for k, f in enumerate(frames) if f.odometry is not None}
    pairs = [(k, k + 1) for k in range(n - 1) if k in odometry_of and k + 1 in odometry_of]
    measured = [np.linalg.inv(odometry_of[a]) @ odometry_of[b] for a, b in pairs]
    steps = np.array([np.linalg.norm(m[:3, 3]) for m in measured])
    sigma_t = odometry_sigma * steps + 0.05
    sigma_r = np.radians(0.5)
    rel_R = Rotation.from_matrix(np.array([m[:3, :3] for m in measured])) if pairs else None
    rel_t = np.array([m[:3, 3] for m in measured]).reshape(-1, 3)

    def unpack(x: Array) -> tuple[Rotation, Array, Array]:
        poses = x[:6 * n].reshape(n, 6)
        return Rotation.from_rotvec(poses[:, :3]), poses[:, 3:], x[6 * n:]

    a_idx = np.array([p[0] for p in pairs], np.intp)
    b_idx = np.array([p[1] for p in pairs], np.intp)
    fx, fy = K[:, 0, 0], K[:, 1, 1]

    def blocks(x: Array) -> _Blocks:
        """Whitened residuals and their Jacobian blocks at ``x`` (rotation columns through
        the right Jacobian of SO(3))."""
        rot, t, delta = unpack(x)
        R = rot.as_matrix()
        Jr = _right_jacobian(x[:6 * n].reshape(n, 6)[:, :3])
        scaled = local * np.exp(delta)[:, None]
        lifted = np.einsum("mij,mj->mi", map_R, scaled)
        Rt = np.swapaxes(R[owner], 1, 2)
        cam = np.einsum("mij,mj->mi", Rt, lifted + map_t - t[owner])
        z = np.where(np.abs(cam[:, 2]) < 1e-6, 1e-6, cam[:, 2])
        projected = np.column_stack([fx * cam[:, 0] / z + K[:, 0, 2],
                                     fy * cam[:, 1] / z + K[:, 1, 2]])
        D = np.zeros((total, 2, 3))
        D[:, 0, 0], D[:, 0, 2] = fx / z, -fx * cam[:, 0] / z ** 2
        D[:, 1, 1], D[:, 1, 2] = fy / z, -fy * cam[:, 1] / z ** 2
        D /= pixel_sigma
        pose = np.concatenate([D @ (_skew(cam) @ Jr[owner]), D @ -Rt], axis=2)  # (M, 2, 6)
        depth = np.einsum("mij,mj->mi", D, np.einsum("mij,mj->mi", Rt, lifted))  # (M, 2)
        odometry = np.zeros((len(pairs), 6))
        J_a, J_b = np.zeros((len(pairs), 6, 6)), np.zeros((len(pairs), 6, 6))
        if rel_R is not None:  # odometry pairs
            Ra = R[a_idx]
            error = (rel_R.inv() * rot[a_idx].inv() * rot[b_idx]).as_rotvec()
            local_t = np.einsum("pji,pj->pi", Ra, t[b_idx] - t[a_idx])  # R_a^T (t_b - t_a)
            odometry[:, :3] = error / sigma_r
            odometry[:, 3:] = (local_t - rel_t) / sigma_t[:, None]
            # d Log(E) = J_r^-1(Log E) (E-side perturbation), E = Rrel^T R_a^T R_b.
            Jinv = _inverse_right_jacobian(error)
            J_a[:, :3, :3] = -(Jinv @ np.swapaxes(R[b_idx], 1, 2) @ Ra @ Jr[a_idx]) / sigma_r
            J_b[:, :3, :3] = (Jinv @ Jr[b_idx]) / sigma_r
            J_a[:, 3:, :3] = (_skew(local_t) @ Jr[a_idx]) / sigma_t[:, None, None]
            J_a[:, 3:, 3:] = -np.swapaxes(Ra, 1, 2) / sigma_t[:, None, None]
            J_b[:, 3:, 3:] = np.swapaxes(Ra, 1, 2) / sigma_t[:, None, None]
        return _Blocks((projected - pixels) / pixel_sigma, delta / prior, odometry, pose,
                       depth, 1.0 / prior, J_a, J_b)

    x0 = np.concatenate([
        np.concatenate([Rotation.from_matrix(f.T_world_cam[:3, :3]).as_rotvec(),
                        f.T_world_cam[:3, 3]]) for f in frames] + [np.zeros(total)])
    system = _System(n, owner, a_idx, b_idx)
    x, current, damping, finite = x0, blocks(x0), 1e-3, True
    cost, normal = current.cost(), system.normal(current)
    for _ in range(max(max_evaluations - 1, 0)):
        step = system.step(normal, damping)
        if step is None or not np.all(np.isfinite(step)):
            finite = False
            break
        trial = blocks(x + step)
        trial_cost = trial.cost()
        if np.isfinite(trial_cost) and trial_cost < cost:
            x, current, cost = x + step, trial, trial_cost
            normal = system.normal(current)
            damping = max(damping / 10, 1e-9)
        else:
            damping *= 10
    rot, t, _ = unpack(x)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = rot.as_matrix(), t
    covariance = system.newest_covariance(normal)
    return WindowSolution(poses, covariance, finite and bool(np.isfinite(cost)), float(cost))


@dataclass(frozen=True)
class _Blocks:
    """Whitened residuals of a window and their Jacobian blocks: reprojection (M, 2) by the
    owner's pose (M, 2, 6) and the landmark's log-depth (M, 2); depth priors (M,) by it (M,);
    odometry (P, 6) by the poses of the pair's frames (P, 6, 6) each."""

    reprojection: Array
    prior: Array
    odometry: Array
    d_reprojection_pose: Array
    d_reprojection_depth: Array
    d_prior_depth: Array
    d_odometry_a: Array
    d_odometry_b: Array

    def cost(self) -> float:
        """Half the Cauchy loss ``log(1 + r^2)`` summed over every residual."""
        squares = np.concatenate([self.reprojection.ravel(), self.prior,
                                  self.odometry.ravel()]) ** 2
        return float(0.5 * np.sum(np.log1p(squares)))


@dataclass(frozen=True)
class _Normal:
    """Cauchy-weighted normal equations, the landmarks' scalar blocks kept apart (they touch
    only their owner's pose) to be eliminated by a Schur complement."""

    poses: Array        # (6n, 6n)
    poses_g: Array      # (6n,)
    cross: Array        # (M, 6): pose-depth coupling of each landmark with its owner's pose
    depths: Array       # (M,)
    depths_g: Array     # (M,)


class _System:
    """The window's structure: which pose owns each landmark, which frames each odometry
    factor joins."""

    def __init__(self, n: int, owner: NDArray[np.intp], a: NDArray[np.intp],
                 b: NDArray[np.intp]) -> None:
        self.n, self.owner, self.a, self.b = n, owner, a, b
        #: (n, M): sums a per-landmark quantity over each pose's landmarks as one product
        self._members = np.zeros((n, len(owner)))
        self._members[owner, np.arange(len(owner))] = 1.0

    def _per_pose(self, values: Array) -> Array:
        """``values`` (M, ...) summed over each pose's landmarks: (n, ...)."""
        return (self._members @ values.reshape(len(values), -1)).reshape(
            (self.n,) + values.shape[1:])

    def normal(self, blocks: _Blocks) -> _Normal:
        """Gauss-Newton normal equations with iteratively reweighted Cauchy weights
        ``1 / (1 + r^2)`` per residual."""
        n = self.n
        w = 1 / (1 + blocks.reprojection ** 2)
        Jp, Jd, r = blocks.d_reprojection_pose, blocks.d_reprojection_depth, blocks.reprojection
        weighted = np.swapaxes(Jp * w[:, :, None], 1, 2)                # (M, 6, 2)
        H = np.zeros((n, n, 6, 6))
        H[np.arange(n), np.arange(n)] = self._per_pose(weighted @ Jp)
        g = self._per_pose((weighted @ r[:, :, None])[:, :, 0])
        w_prior = 1 / (1 + blocks.prior ** 2)
        cross = (weighted @ Jd[:, :, None])[:, :, 0]
        depths = np.sum(w * Jd * Jd, axis=1) + w_prior * blocks.d_prior_depth ** 2
        depths_g = np.sum(w * Jd * r, axis=1) + w_prior * blocks.d_prior_depth * blocks.prior
        if len(self.a):  # each pair's frames differ from every other pair's in one role
            wo = 1 / (1 + blocks.odometry ** 2)
            Ja, Jb, ro = blocks.d_odometry_a, blocks.d_odometry_b, blocks.odometry
            Ja_w, Jb_w = np.swapaxes(Ja * wo[:, :, None], 1, 2), np.swapaxes(Jb * wo[:, :, None],
                                                                             1, 2)
            H[self.a, self.a] += Ja_w @ Ja
            H[self.b, self.b] += Jb_w @ Jb
            ab = Ja_w @ Jb
            H[self.a, self.b] += ab
            H[self.b, self.a] += np.swapaxes(ab, 1, 2)
            g[self.a] += (Ja_w @ ro[:, :, None])[:, :, 0]
            g[self.b] += (Jb_w @ ro[:, :, None])[:, :, 0]
        poses = H.transpose(0, 2, 1, 3).reshape(6 * n, 6 * n)
        return _Normal(poses, g.ravel(), cross, depths, depths_g)

    def _reduced(self, normal: _Normal, depths: Array) -> tuple[Array, Array]:
        """The poses' system with the landmarks eliminated (Schur complement)."""
        n = self.n
        S = normal.poses.reshape(n, 6, n, 6).transpose(0, 2, 1, 3).copy()
        outer = normal.cross[:, :, None] * normal.cross[:, None, :] / depths[:, None, None]
        S[np.arange(n), np.arange(n)] -= self._per_pose(outer)
        b = normal.poses_g.reshape(n, 6) - self._per_pose(
            normal.cross * (normal.depths_g / depths)[:, None])
        return S.transpose(0, 2, 1, 3).reshape(6 * n, 6 * n), b.ravel()

    def step(self, normal: _Normal, damping: float) -> Array | None:
        """The Levenberg-Marquardt step (Marquardt's diagonal scaling) for every variable."""
        n = self.n
        depths = normal.depths * (1 + damping) + 1e-12
        S, b = self._reduced(normal, depths)
        S = S + damping * np.diag(np.diag(normal.poses)) + 1e-9 * np.eye(6 * n)
        try:
            d_poses = np.linalg.solve(S, -b)
        except np.linalg.LinAlgError:
            return None
        d_depths = -(normal.depths_g + np.einsum("mi,mi->m", normal.cross,
                                                 d_poses.reshape(n, 6)[self.owner])) / depths
        return np.concatenate([d_poses, d_depths])

    def newest_covariance(self, normal: _Normal) -> Array:
        """6x6 covariance (translation, rotation) of the last pose: its block of the inverse
        normal matrix, which is the inverse of the landmark-eliminated system."""
        n = self.n
        S, _ = self._reduced(normal, normal.depths + 1e-12)
        S = S + 1e-9 * np.eye(6 * n)
        block = np.linalg.inv(S)[6 * (n - 1):, 6 * (n - 1):]
        reorder = [3, 4, 5, 0, 1, 2]  # variables are (rotation, translation)
        block = block[np.ix_(reorder, reorder)]
        return 0.5 * (block + block.T)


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
