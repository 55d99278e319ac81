"""OGC GeoPose (1.0, Basic-Quaternion) of a camera pose in a map's ENU frame.

A Basic GeoPose is a position (``lat``, ``lon`` in degrees on WGS 84, ``h`` in metres above
the ellipsoid) and a unit quaternion ``x, y, z, w`` that turns the local tangent plane frame
at that position (East, North, Up) into the object's frame. Here the object is the camera,
with the axes of the map's convention (x right, y down, z forward, as OpenCV): the quaternion
is the camera-to-ENU rotation ``R_enu_cam`` whose columns are the camera axes in local ENU.

A map's poses are in the ENU frame of its datum origin; the tangent plane at the camera is
turned from it by the difference in latitude and longitude (about 1e-5 rad per 60 m at
mid-latitudes), which :func:`camera_geopose` applies.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Datum
from sfmap_format.geodesy import enu2geodetic
from sfmap_format.pose import matrix_to_quat_wxyz

__all__ = ["camera_geopose", "ecef_from_enu_rotation"]


def ecef_from_enu_rotation(lat_deg: float, lon_deg: float) -> NDArray[np.float64]:
    """The rotation whose columns are East, North and Up at ``lat_deg, lon_deg`` in ECEF."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    east = [-np.sin(lon), np.cos(lon), 0.0]
    north = [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)]
    up = [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)]
    return np.array([east, north, up]).T


def camera_geopose(T_world_cam: NDArray[np.float64], datum: Datum) -> dict[str, Any] | None:
    """The Basic-Quaternion GeoPose of a camera-to-world pose in ``datum``'s ENU frame; None
    for a map that is not geo-referenced (a local datum has no latitude)."""
    if not datum.is_geodetic:
        return None
    T = np.asarray(T_world_cam, np.float64)
    lat, lon, height = (float(v) for v in enu2geodetic(T[:3, 3], *datum.origin, datum.crs))
    origin_lat, origin_lon = datum.origin[0], datum.origin[1]
    R_local_datum = (ecef_from_enu_rotation(lat, lon).T
                     @ ecef_from_enu_rotation(origin_lat, origin_lon))
    w, x, y, z = (float(v) for v in matrix_to_quat_wxyz(R_local_datum @ T[:3, :3]))  # w >= 0
    return {"position": {"lat": lat, "lon": lon, "h": height},
            "quaternion": {"x": x, "y": y, "z": z, "w": w}}
