"""What a set of GNSS fixes can tell about a trajectory's placement, before any fit.

A similarity fit to fixes is only as good as the fixes' geometry. Four identical fixes fit
scale 0; three nearly collinear phone fixes leave the rotation about their line free, and a
least-squares fit then tilts the map by whatever the noise says. This module measures, from
the fixes alone, which degrees of freedom are observable:

- the weighted principal axes of the fixes in ENU, with their RMS extent ``s_k`` (largest
  first), and the fixes' 1-sigma noise along each axis (``sigma_h`` is a horizontal radial
  sigma, so ``sigma_h / sqrt(2)`` per horizontal axis; ``sigma_v`` vertically);
- the **ratio** ``r_k = sigma_k / (s_k * sqrt(n))``: the 1-sigma uncertainty, in radians, of a
  direction fitted along axis k from n fixes (and, along the main axis, the relative
  uncertainty of the scale);
- heading and scale come from the horizontal main axis (``r_heading``), the tilt (rotation
  about the main axis, i.e. roll / pitch of the map) from the second 3-D axis (``r_tilt``).

Rules (:func:`plan_fit`): heading and scale are observable when ``r_heading <=
MAX_RATIO`` (about 29 degrees / 50 %), weak above ``WEAK_RATIO``; the full 3-D rotation is
fitted only when ``r_tilt <= MAX_TILT_RATIO`` (about 3 degrees), else the source's gravity is
kept and only yaw (+ scale) + translation are fitted. The source's up axis is the cameras'
mean up direction (minus their y axis) when they agree, else the normal of the trajectory's
principal plane, else it must be given (``--up``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ..common.errors import ToolError

__all__ = ["MAX_RATIO", "MAX_TILT_RATIO", "WEAK_RATIO", "FitPlan", "FixGeometry",
           "UnobservableError", "analyse_fixes", "camera_tilt_deg", "plan_fit", "source_up"]

Array = NDArray[np.float64]

#: Above this ratio (radians; relative for scale) heading and scale are not observable.
MAX_RATIO = 0.5
#: Above this ratio the fit is reported as weak (a warning).
WEAK_RATIO = 0.1
#: The full 3-D rotation is fitted only when the tilt ratio is at most this (radians).
MAX_TILT_RATIO = 0.05
#: Cameras whose mean up direction has a resultant length below this do not agree on gravity.
MIN_UP_AGREEMENT = 0.7
#: The cameras' up axis and the normal of their centres' plane further apart than this (degrees)
#: are reported: one of the two estimates of gravity is wrong.
UP_DISAGREEMENT_DEG = 30.0


@dataclass(frozen=True)
class FixGeometry:
    """The fixes' spread against their noise (see the module docstring)."""

    count: int
    #: RMS extent of the fixes along their 3-D principal axes, largest first (metres).
    extent_m: tuple[float, float, float]
    #: RMS extent along the horizontal main axis (metres).
    horizontal_extent_m: float
    #: Median 1-sigma noise of one fix along the horizontal main axis (metres).
    horizontal_sigma_m: float
    heading_ratio: float
    tilt_ratio: float

    @property
    def heading_sigma_deg(self) -> float:
        return float(np.degrees(min(self.heading_ratio, np.pi)))

    @property
    def tilt_sigma_deg(self) -> float:
        return float(np.degrees(min(self.tilt_ratio, np.pi)))

    def to_dict(self) -> dict[str, Any]:
        return {"fixes": self.count, "extent_m": list(self.extent_m),
                "horizontal_extent_m": self.horizontal_extent_m,
                "horizontal_sigma_m": self.horizontal_sigma_m,
                "heading_sigma_deg": _finite(self.heading_sigma_deg),
                "scale_sigma": _finite(min(self.heading_ratio, 1e9)),
                "tilt_sigma_deg": _finite(self.tilt_sigma_deg)}


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def _ratio(sigma: float, extent: float, count: int) -> float:
    return float(sigma / (extent * np.sqrt(count))) if extent > 0 else float("inf")


def analyse_fixes(enu: Array, sigma_h_m: Array, sigma_v_m: Array,
                  weights: Array | None = None) -> FixGeometry:
    """Principal extents of fixes ``enu`` (N, 3) against their sigmas (module docstring)."""
    enu = np.asarray(enu, float)
    w = np.ones(len(enu)) if weights is None else np.asarray(weights, float)
    use = w > 0
    enu, w = enu[use], w[use]
    sigma_h, sigma_v = np.asarray(sigma_h_m, float)[use], np.asarray(sigma_v_m, float)[use]
    count = len(enu)
    if count == 0:
        return FixGeometry(0, (0.0, 0.0, 0.0), 0.0, float("nan"), float("inf"), float("inf"))
    wn = w / w.sum()
    centred = (enu - wn @ enu) * np.sqrt(wn)[:, None]
    _, singular, axes = np.linalg.svd(centred, full_matrices=True)
    extent = np.zeros(3)
    extent[:len(singular)] = singular
    h_singular = np.linalg.svd(centred[:, :2], compute_uv=False)
    h_extent = float(h_singular[0]) if len(h_singular) else 0.0
    per_axis_h = float(np.median(sigma_h)) / np.sqrt(2)
    sigma_v_med = float(np.median(sigma_v))
    # The second 3-D axis mixes horizontal and vertical noise by its direction.
    second = axes[1]
    sigma_second = float(np.sqrt(per_axis_h ** 2 * (second[0] ** 2 + second[1] ** 2)
                                 + sigma_v_med ** 2 * second[2] ** 2))
    return FixGeometry(count=count, extent_m=(float(extent[0]), float(extent[1]),
                                              float(extent[2])),
                       horizontal_extent_m=h_extent, horizontal_sigma_m=per_axis_h,
                       heading_ratio=_ratio(per_axis_h, h_extent, count),
                       tilt_ratio=_ratio(sigma_second, float(extent[1]), count))


@dataclass(frozen=True)
class FitPlan:
    """Which degrees of freedom a geo-referencing fit may estimate."""

    rotation: Literal["full", "yaw"]
    scale: bool
    #: Human-readable warnings (weak geometry) to report with the result.
    warnings: tuple[str, ...] = ()

    @property
    def fitted(self) -> list[str]:
        rotation = ["roll", "pitch", "yaw"] if self.rotation == "full" else ["yaw"]
        return [*rotation, "translation", *(["scale"] if self.scale else [])]

    @property
    def kept(self) -> list[str]:
        return ([] if self.rotation == "full" else ["roll", "pitch"]) + (
            [] if self.scale else ["scale"])


class UnobservableError(ToolError):
    """The fixes cannot determine what the fit needs; the message says why and what to do."""


def plan_fit(geometry: FixGeometry, with_scale: bool) -> FitPlan:
    """The degrees of freedom to fit, or :class:`UnobservableError` (module docstring rules)."""
    g = geometry
    if g.heading_ratio > MAX_RATIO:
        raise UnobservableError(
            f"the {g.count} associated fixes span {g.horizontal_extent_m:.2f} m (RMS) "
            f"horizontally against a fix sigma of {g.horizontal_sigma_m:.2f} m: heading"
            f"{' and scale' if with_scale else ''} cannot be fitted"
            + (f" (1-sigma {g.heading_sigma_deg:.0f} deg)" if np.isfinite(g.heading_ratio)
               else "") + ". Use fixes spread over more of the trajectory, "
            "or place the map without a fit (--origin LAT,LON,H if its frame is already ENU, "
            "--local otherwise)")
    warnings = []
    if g.heading_ratio > WEAK_RATIO:
        warnings.append(f"weak geometry: heading 1-sigma {g.heading_sigma_deg:.1f} deg"
                        + (f", scale 1-sigma {100 * g.heading_ratio:.0f} %" if with_scale
                           else "") + f" from {g.count} fixes over "
                        f"{g.horizontal_extent_m:.1f} m; add fixes or pass --rigid for a "
                        "metric source")
    rotation: Literal["full", "yaw"] = "full" if g.tilt_ratio <= MAX_TILT_RATIO else "yaw"
    return FitPlan(rotation=rotation, scale=with_scale, warnings=tuple(warnings))


def source_up(T_world_cam: Array, up: Array | None = None) -> tuple[Array, str]:
    """The source frame's up direction (unit) and where it came from.

    ``up`` given by the user wins; else the cameras' mean up (minus their y axis, OpenCV
    axes) when they agree; else the trajectory's principal-plane normal, signed by the
    cameras; raises :class:`UnobservableError` when neither can be trusted.
    """
    if up is not None:
        vector = np.asarray(up, float)
        norm = np.linalg.norm(vector)
        if vector.shape != (3,) or not np.isfinite(norm) or norm == 0:
            raise UnobservableError(f"--up must be a non-zero X,Y,Z vector, got {up}")
        return vector / norm, "given (--up)"
    T = np.asarray(T_world_cam, float)
    camera_up = -T[:, :3, 1]
    mean_up = camera_up.mean(axis=0)
    agreement = float(np.linalg.norm(mean_up))
    normal = _plane_normal(T[:, :3, 3])
    if agreement >= MIN_UP_AGREEMENT:
        vector = mean_up / agreement
        source = f"cameras' mean up axis (agreement {agreement:.2f})"
        if normal is not None:
            angle = float(np.degrees(np.arccos(min(abs(float(normal @ vector)), 1.0))))
            if angle > UP_DISAGREEMENT_DEG:
                source += (f"; warning: {angle:.0f} degrees from the normal of the camera "
                           "centres' plane (cameras tilted, or the capture is not level: "
                           "give --up X,Y,Z if the plane is right)")
        return vector, source
    if normal is not None:
        sign = 1.0 if normal @ mean_up >= 0 else -1.0
        return sign * normal, "normal of the trajectory's principal plane"
    raise UnobservableError(
        "the fixes do not constrain roll and pitch, and the source's up direction cannot be "
        f"told (cameras disagree: agreement {agreement:.2f}; the trajectory is not planar); "
        "give it with --up X,Y,Z (source frame)")


def _plane_normal(centres: Array) -> Array | None:
    """The normal of the camera centres' principal plane, when they spread over a plane
    (two clear directions, a thin third), else None."""
    if len(centres) < 3:
        return None
    singular, axes = np.linalg.svd(centres - centres.mean(axis=0), full_matrices=True)[1:]
    if len(singular) < 3 or singular[1] <= 0.1 * singular[0]:
        return None
    return axes[2] if singular[2] < 0.5 * singular[1] else None


def camera_tilt_deg(T_world_cam: Array) -> Array:
    """Angle between each camera's down axis (its y axis) and ENU down, degrees."""
    down = np.asarray(T_world_cam, float)[:, :3, 1]
    cosine = np.clip(-down[:, 2] / np.linalg.norm(down, axis=1), -1.0, 1.0)
    return np.degrees(np.arccos(cosine))
