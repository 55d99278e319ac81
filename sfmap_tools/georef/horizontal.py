"""The horizontal plane of a map's world frame, for anything that measures "horizontally".

A geo-referenced map's world is ENU: up is z, horizontal is (east, north). A map with a
``local`` datum has no known up axis (KITTI's world is its first camera frame: x right, y down,
z forward), so measuring in its x-y plane leaves out the forward direction. Every place that
needs a horizontal plane (evaluation, plots, coverage, MB per km) takes it from here:

- a geodetic datum: ENU, ``(east, north)``;
- a local datum: ``up`` when the user gives it (``--up X,Y,Z``), else the cameras' mean up
  axis (minus their y axis, OpenCV camera axes) when they agree, else the normal of the
  positions' principal plane (:func:`sfmap_tools.georef.fix_geometry.source_up`); the plane's first
  axis is the world x axis projected onto it (or y when x is vertical).

Headings are measured in that plane from its second axis towards its first (for ENU: from
north towards east, degrees).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .fix_geometry import UnobservableError, source_up

__all__ = ["HorizontalPlane", "horizontal_plane"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class HorizontalPlane:
    """Orthonormal horizontal axes (2, 3) of a world frame, its up vector and its origin."""

    axes: Array
    up: Array
    #: How the plane was found, said in outputs ("ENU", "cameras' mean up axis", ...).
    source: str

    def project(self, points: ArrayLike) -> Array:
        """Horizontal coordinates (N, 2) of world points (N, 3)."""
        return np.asarray(points, float).reshape(-1, 3) @ self.axes.T

    def heading_deg(self, directions: ArrayLike) -> Array:
        """Heading of world directions (N, 3), degrees in [0, 360); NaN for vertical ones."""
        flat = self.project(directions)
        heading = (np.degrees(np.arctan2(flat[:, 0], flat[:, 1])) + 360.0) % 360.0
        return np.where(np.hypot(flat[:, 0], flat[:, 1]) > 1e-9, heading, np.nan)

    def to_dict(self) -> dict[str, Any]:
        return {"up": self.up.round(6).tolist(), "source": self.source}


ENU = HorizontalPlane(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), np.array([0.0, 0.0, 1.0]),
                      "ENU (geodetic datum)")


def horizontal_plane(T_world_cam: ArrayLike, geodetic: bool,
                     up: ArrayLike | None = None) -> HorizontalPlane:
    """The horizontal plane of a world frame whose cameras are ``T_world_cam`` (N, 4, 4); see
    the module docstring for the rules. Raises ``ValueError`` when a local frame's up axis
    cannot be told (the message names ``--up``)."""
    if geodetic and up is None:
        return ENU
    T = np.asarray(T_world_cam, float).reshape(-1, 4, 4)
    try:
        vector, source = source_up(T, None if up is None else np.asarray(up, float))
    except UnobservableError as exc:
        raise ValueError(f"cannot tell the horizontal plane of a local map: {exc}") from None
    first = np.array([1.0, 0.0, 0.0])
    if abs(first @ vector) > 0.9:
        first = np.array([0.0, 1.0, 0.0])
    first = first - (first @ vector) * vector
    first /= np.linalg.norm(first)
    second = np.cross(vector, first)
    return HorizontalPlane(np.stack([first, second]), vector, source)
