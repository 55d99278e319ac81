"""Geo-reference a trajectory with GNSS fixes (``sfmap georef`` and ``sfmap build --gnss``).

Mapping output is often in a local SLAM frame while GNSS fixes exist. The estimate is made in
three steps, each reported:

1. **Association.** Each timed fix is paired with the trajectory at its time: the antenna
   position (camera centre + ``R @ lever_arm``) is interpolated linearly between the two frames
   that bracket the fix, when they are at most ``max_gap_s`` apart. Fixes named after images
   (EXIF) pair with the frame of that name.
2. **Observability.** Before any fit, the geometry of the associated fixes against their
   sigmas decides what can be fitted (:mod:`.fix_geometry`): heading and scale need fixes
   spread well beyond their noise, else the run is refused; roll and pitch need fixes off a
   line, else the source's gravity (its cameras' up axis, its principal plane, or ``up``) is
   kept and only yaw (+ scale) and translation are fitted. The result names both lists.
3. **Similarity.** A weighted Umeyama fit (rotation from scipy's ``Rotation.align_vectors``,
   then scale and translation in closed form), re-weighted iteratively with a Cauchy or Huber
   loss on residuals normalised by a robust scale: ``max(1.4826 x median residual, median fix
   sigma)``. A fix whose final residual is above ``outlier_factor`` times that scale is an
   outlier and gets weight 0. ``with_scale=False`` fits a rigid transform (metric SLAM).
4. **Pose graph (optional).** Per-frame poses refined with ``scipy.optimize.least_squares``
   (sparse Jacobian): relative-pose factors between consecutive frames from the trajectory
   (sigma proportional to the distance travelled) and GNSS position factors whitened by each
   fix's sigma, with the same robust weights recomputed between solves. This removes drift
   that one similarity cannot.
5. **Sanity gate.** For sources that ride on the ground the cameras' down axes must stay
   within ``max_tilt_deg`` (median) of ENU down; a fit that tilts the map further is refused.

The datum's ENU origin is the first fix, the centroid of the fixes, or a given point.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from sfmap_format import Datum, ProvenanceEntry, __version__, open_map
from sfmap_format.convert import copy_frames, writer_like
from sfmap_format.geodesy import geodetic2enu
from sfmap_format.writer import now_utc

from ..common.errors import ToolError
from ..common.poses import moved_frame
from .fix_geometry import (
    FitPlan,
    FixGeometry,
    UnobservableError,
    analyse_fixes,
    camera_tilt_deg,
    plan_fit,
    source_up,
)
from .gnss import GnssFixes

__all__ = ["GeorefError", "GeorefOptions", "GeorefResult", "Similarity", "estimate_georef",
           "fit_similarity", "georef_map", "moved_frame"]

Array = NDArray[np.float64]
Origin = Literal["first", "centroid"] | tuple[float, float, float]
Loss = Literal["cauchy", "huber"]

#: Tuning constants for 95 % efficiency on Gaussian residuals.
_LOSS_CONSTANT = {"cauchy": 2.385, "huber": 1.345}
_MIN_FIXES = 3
#: Default sanity gate: median angle of camera down axes from ENU down, degrees.
DEFAULT_MAX_TILT_DEG = 60.0


class GeorefError(ToolError):
    """Geo-referencing is impossible (too few associated fixes, degenerate geometry)."""


@dataclass(frozen=True)
class Similarity:
    """``x_enu = scale * rotation @ x_traj + translation``."""

    scale: float
    rotation: Array
    translation: Array

    def apply_points(self, points: Array) -> Array:
        return self.scale * np.asarray(points, float) @ self.rotation.T + self.translation

    def apply_poses(self, T_world_cam: Array) -> Array:
        """Camera-to-world poses (N, 4, 4) moved into ENU; rotations stay orthonormal."""
        out = np.array(T_world_cam, dtype=np.float64, copy=True)
        out[:, :3, :3] = self.rotation @ out[:, :3, :3]
        out[:, :3, 3] = self.apply_points(out[:, :3, 3])
        return out


def fit_similarity(source: Array, target: Array, weights: Array | None = None,
                   with_scale: bool = True, level: Array | None = None) -> Similarity:
    """Weighted least-squares similarity (Umeyama) taking ``source`` (N, 3) onto ``target``.

    With ``level`` (a rotation taking the source's up axis to ENU up) roll and pitch are kept:
    only the yaw about ENU up, the scale (from horizontal components) and the translation are
    fitted, which needs two distinct points, not three off a line.
    """
    source, target = np.asarray(source, float), np.asarray(target, float)
    w = np.ones(len(source)) if weights is None else np.asarray(weights, float)
    if (w > 0).sum() < _MIN_FIXES:
        raise GeorefError(f"need at least {_MIN_FIXES} weighted correspondences, "
                          f"have {(w > 0).sum()}")
    wn = w / w.sum()
    if level is not None:
        source = source @ np.asarray(level, float).T
    mu_s, mu_t = wn @ source, wn @ target
    src, dst = source - mu_s, target - mu_t
    spread = np.sqrt(wn @ (src ** 2).sum(axis=1))
    if spread < 1e-6:
        raise GeorefError("the trajectory does not move: its positions cannot fix a transform")
    if level is None:
        if np.linalg.matrix_rank(src[w > 0], tol=1e-3 * spread) < 2:
            raise GeorefError("the associated positions are collinear; rotation about the line "
                              "is not observable (keep the source's gravity: --keep-gravity)")
        rotation = Rotation.align_vectors(dst, src, weights=w)[0].as_matrix()
        moved = src @ rotation.T
        scale = float(wn @ np.einsum("ij,ij->i", dst, moved) / (wn @ (src ** 2).sum(1))
                      ) if with_scale else 1.0
    else:
        cross = wn @ (src[:, 0] * dst[:, 1] - src[:, 1] * dst[:, 0])
        dot = wn @ (src[:, 0] * dst[:, 0] + src[:, 1] * dst[:, 1])
        yaw = Rotation.from_euler("z", np.arctan2(cross, dot)).as_matrix()
        horizontal = wn @ (src[:, :2] ** 2).sum(1)
        if horizontal < 1e-12:
            raise GeorefError("the trajectory does not move horizontally: heading cannot be "
                              "fitted")
        scale = float(np.hypot(cross, dot) / horizontal) if with_scale else 1.0
        rotation = yaw @ np.asarray(level, float)
        mu_s = mu_s @ np.asarray(level, float)  # back in the source frame
    return Similarity(scale, rotation, mu_t - scale * rotation @ mu_s)


def _level(up: Array) -> Array:
    """The smallest rotation taking ``up`` (unit) onto ENU up (0, 0, 1)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    sin, cos = np.linalg.norm(axis), float(up @ z)
    if sin < 1e-12:
        return np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
    return Rotation.from_rotvec(axis / sin * np.arctan2(sin, cos)).as_matrix()


@dataclass
class GeorefResult:
    datum: Datum
    similarity: Similarity
    fixes_total: int
    fixes_associated: int
    fixes_rejected: int
    rmse_m: float
    rmse_horizontal_m: float
    residual_scale_m: float
    #: Poses after the pose graph (N, 4, 4), or None when not refined.
    refined_poses: Array | None = None
    rmse_refined_m: float | None = None
    inlier: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    geometry: FixGeometry | None = None
    plan: FitPlan | None = None
    #: Where the kept gravity came from (yaw-only fits), else None.
    up_source: str | None = None
    #: Median angle of the cameras' down axes from ENU down after the fit, degrees.
    camera_tilt_deg: float | None = None
    warnings: list[str] = field(default_factory=list)

    def apply(self, T_world_cam: Array) -> Array:
        """The trajectory's poses in the datum's ENU frame (refined ones when available)."""
        if self.refined_poses is not None:
            return self.refined_poses
        return self.similarity.apply_poses(np.asarray(T_world_cam, float))

    def to_dict(self) -> dict[str, Any]:
        yaw = np.degrees(np.arctan2(self.similarity.rotation[1, 0], self.similarity.rotation[0, 0]))
        return {"datum": self.datum.to_dict(), "scale": self.similarity.scale,
                "yaw_deg": float(yaw), "translation_m": self.similarity.translation.tolist(),
                "fixes_total": self.fixes_total, "fixes_associated": self.fixes_associated,
                "fixes_rejected": self.fixes_rejected, "rmse_m": self.rmse_m,
                "rmse_horizontal_m": self.rmse_horizontal_m,
                "residual_scale_m": self.residual_scale_m,
                "pose_graph": self.refined_poses is not None,
                "rmse_refined_m": self.rmse_refined_m,
                "fitted": self.plan.fitted if self.plan else None,
                "kept": self.plan.kept if self.plan else None,
                "up_source": self.up_source,
                "geometry": self.geometry.to_dict() if self.geometry else None,
                "camera_tilt_median_deg": self.camera_tilt_deg,
                "warnings": list(self.warnings)}


@dataclass(frozen=True)
class _Pairs:
    """Fix k is at ``(1 - alpha) * antenna[lo] + alpha * antenna[hi]``."""

    fix: NDArray[np.intp]
    lo: NDArray[np.intp]
    hi: NDArray[np.intp]
    alpha: Array


def _associate(times_ns: NDArray[np.int64], names: list[str] | None, fixes: GnssFixes,
               max_gap_s: float, time_offset_s: float) -> _Pairs:
    if fixes.names is not None:
        if names is None:
            raise GeorefError("fixes are named after images but the frames have no names")
        index = {name: i for i, name in enumerate(names)}
        pairs = [(k, index[n]) for k, n in enumerate(fixes.names) if n in index]
        fix = np.array([p[0] for p in pairs], np.intp)
        frame = np.array([p[1] for p in pairs], np.intp)
        return _Pairs(fix, frame, frame, np.zeros(len(fix)))
    t = np.asarray(times_ns, np.int64)
    order = np.argsort(t, kind="stable")
    # Relative to the first frame in int64 before any float: absolute ns do not fit float64.
    t0 = t[order[0]] if len(t) else np.int64(0)
    ts = (t[order] - t0).astype(np.float64)
    tf = (fixes.time_ns - t0).astype(np.float64) - time_offset_s * 1e9
    hi = np.searchsorted(ts, tf, side="left")
    exact = (hi < len(ts)) & (ts[np.minimum(hi, len(ts) - 1)] == tf)
    lo = np.where(exact, hi, hi - 1)
    ok = (lo >= 0) & (hi < len(ts))
    lo_c, hi_c = np.clip(lo, 0, len(ts) - 1), np.clip(hi, 0, len(ts) - 1)
    gap = ts[hi_c] - ts[lo_c]
    ok &= gap <= max_gap_s * 1e9
    alpha = np.where(gap > 0, (tf - ts[lo_c]) / np.where(gap > 0, gap, 1.0), 0.0)
    keep = np.flatnonzero(ok)
    return _Pairs(keep, order[lo_c[keep]], order[hi_c[keep]], alpha[keep])


def _antenna(T: Array, lever_arm: Array, pairs: _Pairs) -> Array:
    antenna = T[:, :3, 3] + T[:, :3, :3] @ lever_arm
    a = pairs.alpha[:, None]
    return (1 - a) * antenna[pairs.lo] + a * antenna[pairs.hi]


def _robust_weights(normalised: Array, loss: Loss) -> Array:
    c = _LOSS_CONSTANT[loss]
    if loss == "cauchy":
        return 1.0 / (1.0 + (normalised / c) ** 2)
    return np.minimum(1.0, c / np.maximum(normalised, 1e-12))


def _origin(fixes: GnssFixes, origin: Origin) -> Datum:
    if origin == "first":
        lat, lon, h = fixes.lat_deg[0], fixes.lon_deg[0], fixes.height_m[0]
    elif origin == "centroid":
        lat, lon, h = fixes.lat_deg.mean(), fixes.lon_deg.mean(), fixes.height_m.mean()
    else:
        lat, lon, h = origin
    return Datum(origin_lat_deg=float(lat), origin_lon_deg=float(lon), origin_height_m=float(h))


@dataclass(frozen=True)
class GeorefOptions:
    """How :func:`estimate_georef` fits (``sfmap georef``, ``sfmap build --georef``).

    ``lever_arm`` is the antenna position in the camera frame (metres); ``with_scale`` False
    fits a rigid transform; ``time_offset_s`` is added to the trajectory's clock to reach the
    fixes' clock and ``max_gap_s`` bounds the frames a fix is interpolated between;
    ``odometry_sigma`` is the pose graph's relative-pose sigma as a fraction of the distance
    travelled. ``keep_gravity`` fits yaw only whatever the fixes' geometry; ``up`` is the
    source frame's up axis (else estimated); ``max_tilt_deg`` is the sanity gate (None: off,
    e.g. aerial)."""

    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    with_scale: bool = True
    loss: Loss = "cauchy"
    outlier_factor: float = 3.0
    origin: Origin = "first"
    max_gap_s: float = 1.0
    time_offset_s: float = 0.0
    pose_graph: bool = False
    odometry_sigma: float = 0.02
    iterations: int = 10
    keep_gravity: bool = False
    up: tuple[float, float, float] | None = None
    max_tilt_deg: float | None = DEFAULT_MAX_TILT_DEG

    def to_dict(self) -> dict[str, Any]:
        """The options as JSON values (provenance parameters)."""
        return {name: (list(value) if isinstance(value, tuple) else value)
                for name, value in asdict(self).items()}


def estimate_georef(T_world_cam: Array, times_ns: NDArray[np.int64], fixes: GnssFixes, *,
                    names: list[str] | None = None, options: GeorefOptions | None = None,
                    **overrides: Any) -> GeorefResult:
    """Estimate the trajectory-to-ENU transform (see the module docstring).

    ``T_world_cam`` (N, 4, 4) camera-to-world poses with times ``times_ns`` (or ``names`` for
    EXIF fixes); ``options`` say how to fit, ``overrides`` replace some of its fields by name
    (``estimate_georef(T, t, fixes, pose_graph=True)``). Raises :class:`GeorefError` when
    the fixes cannot determine the transform.
    """
    opts = replace(options or GeorefOptions(), **overrides)
    T = np.asarray(T_world_cam, float)
    lever = np.asarray(opts.lever_arm, float)
    up = None if opts.up is None else np.asarray(opts.up, float)
    if len(fixes) == 0:
        raise GeorefError("no GNSS fixes")
    datum = _origin(fixes, opts.origin)
    target_all = geodetic2enu(fixes.lat_deg, fixes.lon_deg, fixes.height_m, *datum.origin)
    pairs = _associate(np.asarray(times_ns), names, fixes, opts.max_gap_s, opts.time_offset_s)
    if len(pairs.fix) < _MIN_FIXES:
        raise GeorefError(f"only {len(pairs.fix)} of {len(fixes)} fixes fall on the trajectory "
                          f"(within {opts.max_gap_s} s of its frames); check the clocks "
                          "(--time-offset) or the image names")
    target = target_all[pairs.fix]
    sigma_h, sigma_v = fixes.sigma_h_m[pairs.fix], fixes.sigma_v_m[pairs.fix]
    sigma = np.sqrt(sigma_h ** 2 + sigma_v ** 2)
    source = _antenna(T, lever, pairs)
    try:
        geometry = analyse_fixes(target, sigma_h, sigma_v)
        plan = _plan(geometry, opts.with_scale, opts.keep_gravity)
        level, up_source = None, None
        for _ in range(2):  # once more when the inliers' geometry asks for another plan
            if plan.rotation == "yaw" and level is None:
                up_vector, up_source = source_up(T, up)
                level = _level(up_vector)
            weights, inlier, scale = _robust_fit(source, target, sigma, plan, level, opts.loss,
                                                 opts.outlier_factor, opts.iterations)
            geometry = analyse_fixes(target, sigma_h, sigma_v, weights)
            inlier_plan = _plan(geometry, opts.with_scale, opts.keep_gravity)
            changed, plan = inlier_plan.rotation != plan.rotation, inlier_plan
            if not changed:
                break
    except UnobservableError as exc:
        raise GeorefError(str(exc)) from None
    if plan.rotation == "full":
        level, up_source = None, None
    sim = fit_similarity(source, target, weights, opts.with_scale, level)
    error = sim.apply_points(source) - target
    residual = np.linalg.norm(error, axis=1)
    result = GeorefResult(
        datum=datum, similarity=sim, fixes_total=len(fixes), fixes_associated=len(pairs.fix),
        fixes_rejected=int((~inlier).sum()), rmse_m=_rms(residual[inlier]),
        rmse_horizontal_m=_rms(np.linalg.norm(error[inlier, :2], axis=1)),
        residual_scale_m=scale, inlier=inlier, geometry=geometry, plan=plan,
        up_source=up_source, warnings=list(plan.warnings))
    if opts.pose_graph:
        refined = _refine(sim.apply_poses(T), target, fixes, pairs, lever, inlier,
                          opts.loss, opts.odometry_sigma)
        result.refined_poses = refined
        result.rmse_refined_m = _rms(np.linalg.norm(
            _antenna(refined, lever, pairs)[inlier] - target[inlier], axis=1))
    result.camera_tilt_deg = float(np.median(camera_tilt_deg(result.apply(T))))
    if opts.max_tilt_deg is not None and result.camera_tilt_deg > opts.max_tilt_deg:
        raise GeorefError(
            f"the fit tilts the map: the cameras' down axes end a median "
            f"{result.camera_tilt_deg:.0f} deg from ENU down (gate {opts.max_tilt_deg:g} deg; "
            f"fitted {', '.join(plan.fitted)}). The fixes do not constrain the orientation: "
            "keep the source's gravity (--keep-gravity, --up X,Y,Z), or pass --max-tilt 180 "
            "for a source that does not ride on the ground (aerial)")
    return result


def _plan(geometry: FixGeometry, with_scale: bool, keep_gravity: bool) -> FitPlan:
    plan = plan_fit(geometry, with_scale)
    return replace(plan, rotation="yaw") if keep_gravity else plan


def _robust_fit(source: Array, target: Array, sigma: Array, plan: FitPlan,
                level: Array | None, loss: Loss, outlier_factor: float, iterations: int
                ) -> tuple[Array, NDArray[np.bool_], float]:
    """Iteratively re-weighted fits; returns the weights, the inliers and the residual scale."""
    weights = np.ones(len(target))
    for _ in range(iterations):
        sim = fit_similarity(source, target, weights, plan.scale,
                             level if plan.rotation == "yaw" else None)
        residual = np.linalg.norm(sim.apply_points(source) - target, axis=1)
        scale = max(1.4826 * float(np.median(residual)), float(np.median(sigma)), 1e-3)
        inlier = residual <= outlier_factor * scale
        weights = _robust_weights(residual / scale, loss) * inlier
    return weights, inlier, scale


def _rms(values: Array) -> float:
    return float(np.sqrt(np.mean(values ** 2))) if len(values) else float("nan")


def _refine(T0: Array, target: Array, fixes: GnssFixes, pairs: _Pairs,
            lever: Array, inlier: NDArray[np.bool_], loss: Loss, odometry_sigma: float,
            rounds: int = 3) -> Array:
    """Pose-graph refinement of ENU poses ``T0`` (see step 3 of the module docstring)."""
    n = len(T0)
    if n < 2:
        return T0
    rel = np.linalg.inv(T0[:-1]) @ T0[1:]  # similarity-applied, so already at ENU scale
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    sigma_t = np.maximum(odometry_sigma * step, 0.01)[:, None]
    sigma_r = np.maximum(np.radians(0.1) * step, np.radians(0.05))[:, None]
    rel_rot = Rotation.from_matrix(rel[:, :3, :3])
    rel_t = rel[:, :3, 3]
    fix_sigma = np.column_stack([fixes.sigma_h_m[pairs.fix] / np.sqrt(2)] * 2
                                + [fixes.sigma_v_m[pairs.fix]])
    use = np.flatnonzero(inlier)
    lo, hi, alpha = pairs.lo[use], pairs.hi[use], pairs.alpha[use, None]
    goal, whiten = target[use], fix_sigma[use]

    def unpack(x: Array) -> tuple[Rotation, Array]:
        x = x.reshape(n, 6)
        return Rotation.from_rotvec(x[:, :3]), x[:, 3:]

    def residuals(x: Array, weights: Array) -> Array:
        rot, t = unpack(x)
        r_i, r_j = rot[:-1], rot[1:]
        odo_r = (rel_rot.inv() * r_i.inv() * r_j).as_rotvec() / sigma_r
        odo_t = (r_i.inv().apply(t[1:] - t[:-1]) - rel_t) / sigma_t
        antenna = t + rot.apply(lever)
        predicted = (1 - alpha) * antenna[lo] + alpha * antenna[hi]
        gnss = (predicted - goal) / whiten * np.sqrt(weights)[:, None]
        return np.concatenate([odo_r.ravel(), odo_t.ravel(), gnss.ravel()])

    sparsity = lil_matrix((6 * (n - 1) + 3 * len(use), 6 * n), dtype=np.int8)
    for k in range(n - 1):
        for block in (0, 3 * (n - 1)):
            rows = slice(block + 3 * k, block + 3 * k + 3)
            sparsity[rows, 6 * k:6 * k + 12] = 1
    base = 6 * (n - 1)
    for m, (a, b) in enumerate(zip(lo, hi)):
        for frame in {int(a), int(b)}:
            sparsity[base + 3 * m:base + 3 * m + 3, 6 * frame:6 * frame + 6] = 1
    x = np.column_stack([Rotation.from_matrix(T0[:, :3, :3]).as_rotvec(), T0[:, :3, 3]]).ravel()
    weights = np.ones(len(use))
    for _ in range(rounds):
        x = least_squares(residuals, x, jac_sparsity=sparsity.tocsr(), args=(weights,),
                          method="trf", x_scale="jac", max_nfev=50).x
        rot, t = unpack(x)
        antenna = t + rot.apply(lever)
        normalised = np.linalg.norm(((1 - alpha) * antenna[lo] + alpha * antenna[hi] - goal)
                                    / whiten, axis=1)
        weights = _robust_weights(normalised, loss)
    rot, t = unpack(x)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = rot.as_matrix()
    out[:, :3, 3] = t
    return out


def georef_map(source: str | os.PathLike[str], target: str | os.PathLike[str],
               fixes: GnssFixes, *, options: GeorefOptions | None = None,
               overwrite: bool = False, progress: Callable[[int], None] | None = None,
               **overrides: Any) -> GeorefResult:
    """Geo-reference the map ``source`` with ``fixes`` and write it to ``target``.

    Frames are associated by timestamp (or by frame id for named fixes); ``options`` and
    ``overrides`` as in :func:`estimate_georef`. Images, depth and descriptors are copied
    unchanged; the pose of every frame is moved into the new datum's ENU frame and the run is
    logged in provenance.
    """
    opts = replace(options or GeorefOptions(), **overrides)
    with open_map(source) as sfmap:
        table = sfmap.frames
        poses = table.T_world_cam
        # Named fixes (photo EXIF) match a frame id, or the id less its "session-" prefix.
        names = [str(f).removeprefix(f"{s}-") for f, s in zip(table.frame_id, table.session_id)]
        result = estimate_georef(poses, table.timestamp_ns, fixes, names=names, options=opts)
        moved = result.apply(poses)
        entry = ProvenanceEntry(
            operation="georef", time_utc=now_utc(), tool="sfmap georef",
            tool_version=__version__, inputs=({"path": str(source)}, {"path": fixes.source}),
            parameters=opts.to_dict(),
            result=result.to_dict())
        with writer_like(sfmap, target, overwrite=overwrite, keep_identity=False,
                         datum=result.datum) as writer:
            copy_frames(sfmap, writer, progress=progress,
                        edit=lambda i, f: moved_frame(f, moved[i], result.similarity.scale))
            writer.add_provenance(entry)
    return result
