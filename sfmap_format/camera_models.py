"""Projection and unprojection for every camera model of the spec (CAM-1), as COLMAP defines
them.

Each model maps a camera-frame point to pixels in three steps:

1. **ideal coordinates** ``m`` (2-vector): perspective models use ``(x / z, y / z)`` (only
   ``z > 0`` projects); fisheye models use the equidistant ``theta * (x, y) / r`` with
   ``theta = atan2(r, z)``, ``r = |(x, y)|``, which also covers rays beyond 90 degrees;
2. **distortion** ``d = D(m)`` in normalised coordinates (the model's polynomial);
3. **pixels** ``(fx * d_x + cx, fy * d_y + cy)``, integer pixel centres (spec CAM).

Unprojection inverts step 3 in closed form and step 2 with a vectorised Newton solve (a
numerical 2x2 Jacobian, started at ``m = d``); a pixel whose solve does not converge to 1e-9
(outside the model's monotonic range) is invalid. OpenCV's own functions are not used: its
``undistortPoints`` treats k3..k4 of a fisheye as radial-tangential terms and runs a fixed
small number of iterations.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["FISHEYE_MODELS", "is_distorted", "normalised_rays", "project", "unproject"]

Array = NDArray[np.float64]

#: Models whose ideal coordinates are equidistant angles (COLMAP's fisheye family).
FISHEYE_MODELS = frozenset({"OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE",
                            "THIN_PRISM_FISHEYE"})
_NEWTON_ITERATIONS = 30
_CONVERGED = 1e-9


def _split(model: str, params: tuple[float, ...]) -> tuple[float, float, float, float,
                                                           tuple[float, ...]]:
    """fx, fy, cx, cy and the distortion parameters of a model's parameter list."""
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE",
                 "RADIAL_FISHEYE"):
        f, cx, cy, *rest = params
        return f, f, cx, cy, tuple(rest)
    fx, fy, cx, cy, *rest = params
    return fx, fy, cx, cy, tuple(rest)


def _radial_poly(r2: Array, k: tuple[float, ...]) -> Array:
    """1 + k1 r2 + k2 r2^2 + ..."""
    out = np.ones_like(r2)
    power = np.ones_like(r2)
    for coefficient in k:
        power = power * r2
        out = out + coefficient * power
    return out


def _tangential(x: Array, y: Array, r2: Array, p1: float, p2: float) -> tuple[Array, Array]:
    return 2 * p1 * x * y + p2 * (r2 + 2 * x * x), 2 * p2 * x * y + p1 * (r2 + 2 * y * y)


def _distortion(model: str, k: tuple[float, ...]) -> Callable[[Array], Array]:
    """The model's map from ideal coordinates (M, 2) to distorted ones (M, 2)."""

    def radial(coefficients: tuple[float, ...]) -> Callable[[Array], Array]:
        return lambda m: m * _radial_poly((m * m).sum(1), coefficients)[:, None]

    def opencv(m: Array, numerator: tuple[float, ...], denominator: tuple[float, ...],
               p1: float, p2: float, s: tuple[float, ...] = ()) -> Array:
        x, y = m[:, 0], m[:, 1]
        r2 = x * x + y * y
        factor = _radial_poly(r2, numerator) / _radial_poly(r2, denominator)
        dx, dy = _tangential(x, y, r2, p1, p2)
        if s:
            dx, dy = dx + s[0] * r2, dy + s[1] * r2
        return np.column_stack([x * factor + dx, y * factor + dy])

    match model:
        case "SIMPLE_PINHOLE" | "PINHOLE":
            return lambda m: m
        case "SIMPLE_RADIAL" | "SIMPLE_RADIAL_FISHEYE":
            return radial(k[:1])
        case "RADIAL" | "RADIAL_FISHEYE":
            return radial(k[:2])
        case "OPENCV_FISHEYE":
            return radial(k[:4])
        case "OPENCV":
            return lambda m: opencv(m, k[:2], (), k[2], k[3])
        case "FULL_OPENCV":
            # OpenCV's rational order: k1 k2 p1 p2 k3 k4 k5 k6.
            return lambda m: opencv(m, (k[0], k[1], k[4]), (k[5], k[6], k[7]), k[2], k[3])
        case "THIN_PRISM_FISHEYE":
            # k1 k2 p1 p2 k3 k4 sx1 sy1 on the equidistant coordinates.
            return lambda m: opencv(m, (k[0], k[1], k[4], k[5]), (), k[2], k[3], (k[6], k[7]))
        case "FOV":
            omega = k[0]

            def fov(m: Array) -> Array:
                r = np.sqrt((m * m).sum(1))
                if abs(omega) < 1e-9:
                    return m.copy()
                scale = 2 * np.tan(omega / 2)
                with np.errstate(invalid="ignore", divide="ignore"):
                    factor = np.where(r > 1e-12, np.arctan(r * scale) / (r * omega),
                                      scale / omega)
                return m * factor[:, None]
            return fov
    raise ValueError(f"unknown camera model {model!r}")


def _ideal(model: str, points: Array) -> tuple[Array, NDArray[np.bool_]]:
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    if model in FISHEYE_MODELS:
        r = np.hypot(x, y)
        theta = np.arctan2(r, z)
        with np.errstate(invalid="ignore", divide="ignore"):
            factor = np.where(r > 1e-15, theta / np.where(r > 1e-15, r, 1.0),
                              1.0 / np.where(z > 0, z, 1.0))
        valid = np.isfinite(points).all(1) & (np.linalg.norm(points, axis=1) > 0)
        return np.column_stack([x * factor, y * factor]), valid
    valid = np.isfinite(points).all(1) & (z > 0)
    safe_z = np.where(valid, z, 1.0)
    return np.column_stack([x / safe_z, y / safe_z]), valid


def project(model: str, params: tuple[float, ...], points: ArrayLike
            ) -> tuple[Array, NDArray[np.bool_]]:
    """Pixels (M, 2) of camera-frame points (M, 3) and which of them project (in front of a
    perspective camera; any direction but the origin for a fisheye)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    fx, fy, cx, cy, k = _split(model, params)
    ideal, valid = _ideal(model, pts)
    distorted = _distortion(model, k)(ideal)
    pixels = distorted * [fx, fy] + [cx, cy]
    valid &= np.isfinite(pixels).all(1)
    return pixels, valid


def _undistort(distort: Callable[[Array], Array], target: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Solve ``distort(m) = target`` for m with Newton steps (forward-difference Jacobian),
    iterating only on the rows not converged yet."""
    m = target.copy()
    active = np.flatnonzero(np.isfinite(target).all(axis=1))
    eps = 1e-7
    for _ in range(_NEWTON_ITERATIONS):
        if not len(active):
            break
        x, goal = m[active], target[active]
        f0 = distort(x)
        f = f0 - goal
        jx = (distort(x + [eps, 0.0]) - f0) / eps
        jy = (distort(x + [0.0, eps]) - f0) / eps
        a, b, c, d = jx[:, 0], jy[:, 0], jx[:, 1], jy[:, 1]
        det = a * d - b * c
        ok = np.abs(det) > 1e-12
        det = np.where(ok, det, 1.0)
        step = np.column_stack([(d * f[:, 0] - b * f[:, 1]) / det,
                                (-c * f[:, 0] + a * f[:, 1]) / det])
        m[active] = x - np.where(ok[:, None], step, 0.0)
        moving = ok & np.isfinite(step).all(axis=1) & (np.abs(step).max(axis=1) > 1e-13)
        active = active[moving]
    residual = np.abs(distort(m) - target).max(axis=1) if len(m) else np.zeros(0)
    return m, np.isfinite(m).all(1) & (residual < _CONVERGED)


def unproject(model: str, params: tuple[float, ...], pixels: ArrayLike
              ) -> tuple[Array, NDArray[np.bool_]]:
    """Unit rays (M, 3) in the camera frame through pixels (M, 2), and which are valid."""
    px = np.asarray(pixels, np.float64).reshape(-1, 2)
    fx, fy, cx, cy, k = _split(model, params)
    target = (px - [cx, cy]) / [fx, fy]
    if is_distorted(model, params):
        ideal, valid = _undistort(_distortion(model, k), target)
    else:
        ideal, valid = target, np.asarray(np.isfinite(target).all(axis=1))
    if model in FISHEYE_MODELS:
        theta = np.hypot(ideal[:, 0], ideal[:, 1])
        valid &= theta < np.pi
        with np.errstate(invalid="ignore", divide="ignore"):
            factor = np.where(theta > 1e-15, np.sin(theta) / np.where(theta > 1e-15, theta, 1),
                              1.0)
        rays = np.column_stack([ideal * factor[:, None], np.cos(theta)])
    else:
        rays = np.column_stack([ideal, np.ones(len(ideal))])
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    rays[~valid] = np.nan
    return rays, valid


def normalised_rays(model: str, params: tuple[float, ...], pixels: ArrayLike) -> Array:
    """``(x / z, y / z)`` (M, 2) of the rays through pixels: NaN where a ray is invalid or
    does not point forward (z <= 1e-6), so z-depth lifting never uses it."""
    rays, valid = unproject(model, params, pixels)
    forward = valid & (rays[:, 2] > 1e-6)
    out = np.full((len(rays), 2), np.nan)
    out[forward] = rays[forward, :2] / rays[forward, 2:3]
    return out


def is_distorted(model: str, params: tuple[float, ...]) -> bool:
    """Whether pixels of this camera differ from a pinhole with the same focal and centre."""
    if model in FISHEYE_MODELS:
        return True
    return any(p != 0 for p in _split(model, params)[4])
