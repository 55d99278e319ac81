"""Geodetic conversions between latitude/longitude/height, ECEF and a local ENU frame.

Units and axes, once for the whole module: angles in degrees, lengths in metres; geodetic
tuples are ``(lat, lon, h)`` with ``h`` the ellipsoidal height of the datum's CRS; ECEF
(EPSG:4978) and ENU vectors are ``(..., 3)`` arrays. ENU axes: x east, y north, z up, at the
datum origin. Ellipsoid maths is pyproj's; this module only adds the tangent-frame rotation.
Transformers are built once per CRS and cached.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer

__all__ = [
    "DEFAULT_CRS",
    "ECEF_CRS",
    "ecef2enu",
    "ecef2geodetic",
    "ecef_to_enu_rotation",
    "enu2ecef",
    "enu2geodetic",
    "geodetic2ecef",
    "geodetic2enu",
    "rebase_enu",
]

DEFAULT_CRS = "EPSG:4979"
ECEF_CRS = "EPSG:4978"

Array = NDArray[np.float64]


@lru_cache(maxsize=16)
def _to_ecef(crs: str) -> Transformer:
    source = CRS.from_user_input(crs)
    if not source.is_geographic or len(source.axis_info) != 3:
        raise ValueError(f"{crs} is not a 3-D geographic CRS (latitude, longitude, height)")
    return Transformer.from_crs(source, CRS.from_user_input(ECEF_CRS), always_xy=True)


def geodetic2ecef(lat: ArrayLike, lon: ArrayLike, h: ArrayLike, crs: str = DEFAULT_CRS) -> Array:
    """ECEF coordinates ``(..., 3)`` of geodetic points in ``crs`` (degrees, metres)."""
    x, y, z = _to_ecef(crs).transform(np.asarray(lon, float), np.asarray(lat, float),
                                      np.asarray(h, float))
    return np.stack(np.broadcast_arrays(x, y, z), axis=-1).astype(np.float64)


def ecef2geodetic(ecef: ArrayLike, crs: str = DEFAULT_CRS) -> tuple[Array, Array, Array]:
    """``(lat, lon, h)`` in ``crs`` of ECEF points ``(..., 3)``."""
    ecef = np.asarray(ecef, dtype=np.float64)
    lon, lat, h = _to_ecef(crs).transform(ecef[..., 0], ecef[..., 1], ecef[..., 2],
                                          direction="INVERSE")
    return np.asarray(lat, float), np.asarray(lon, float), np.asarray(h, float)


def ecef_to_enu_rotation(lat0: float, lon0: float) -> Array:
    """Rotation ``R`` with ``v_enu = R @ v_ecef`` for the tangent frame at ``(lat0, lon0)``."""
    phi, lam = np.radians(lat0), np.radians(lon0)
    sp, cp, sl, cl = np.sin(phi), np.cos(phi), np.sin(lam), np.cos(lam)
    return np.array([
        [-sl, cl, 0.0],
        [-sp * cl, -sp * sl, cp],
        [cp * cl, cp * sl, sp],
    ])


def ecef2enu(ecef: ArrayLike, lat0: float, lon0: float, h0: float,
             crs: str = DEFAULT_CRS) -> Array:
    """ENU coordinates of ECEF points relative to the origin ``(lat0, lon0, h0)``."""
    origin = geodetic2ecef(lat0, lon0, h0, crs)
    return (np.asarray(ecef, float) - origin) @ ecef_to_enu_rotation(lat0, lon0).T


def enu2ecef(enu: ArrayLike, lat0: float, lon0: float, h0: float,
             crs: str = DEFAULT_CRS) -> Array:
    """ECEF coordinates of ENU points relative to the origin ``(lat0, lon0, h0)``."""
    origin = geodetic2ecef(lat0, lon0, h0, crs)
    return np.asarray(enu, float) @ ecef_to_enu_rotation(lat0, lon0) + origin


def geodetic2enu(lat: ArrayLike, lon: ArrayLike, h: ArrayLike, lat0: float, lon0: float,
                 h0: float, crs: str = DEFAULT_CRS) -> Array:
    """ENU coordinates ``(..., 3)`` of geodetic points relative to ``(lat0, lon0, h0)``."""
    return ecef2enu(geodetic2ecef(lat, lon, h, crs), lat0, lon0, h0, crs)


def enu2geodetic(enu: ArrayLike, lat0: float, lon0: float, h0: float,
                 crs: str = DEFAULT_CRS) -> tuple[Array, Array, Array]:
    """``(lat, lon, h)`` of ENU points relative to ``(lat0, lon0, h0)``."""
    return ecef2geodetic(enu2ecef(enu, lat0, lon0, h0, crs), crs)


def rebase_enu(t_world_cam: ArrayLike, R_world_cam: ArrayLike,
               source_origin: tuple[float, float, float], target_origin: tuple[float, float, float],
               source_crs: str = DEFAULT_CRS, target_crs: str = DEFAULT_CRS,
               ) -> tuple[Array, Array]:
    """Re-express camera poses from one ENU datum origin in another, exactly, through ECEF.

    Origins are ``(lat, lon, h)``. Returns the new ``(t_world_cam (N,3), R_world_cam (N,3,3))``.
    Positions go through pyproj's ECEF conversion; rotations are composed with the two
    tangent-frame rotations, so the result stays rigid.
    """
    t = np.asarray(t_world_cam, float)
    rotation = np.asarray(R_world_cam, float)
    ecef = enu2ecef(t, *source_origin, crs=source_crs)
    t_new = ecef2enu(ecef, *target_origin, crs=target_crs)
    r_src = ecef_to_enu_rotation(source_origin[0], source_origin[1])
    r_dst = ecef_to_enu_rotation(target_origin[0], target_origin[1])
    return t_new, (r_dst @ r_src.T) @ rotation
