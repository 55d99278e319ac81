"""The frame table as rows of plain values (for ``sfmap frames``, CSV and JSON export)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfmap_format import SfMap
from sfmap_format.geodesy import enu2geodetic

__all__ = ["FRAME_FIELDS", "frame_rows"]

FRAME_FIELDS = ("frame_id", "session_id", "camera_id", "timestamp_ns", "time_system",
                "tx", "ty", "tz", "qw", "qx", "qy", "qz", "lat_deg", "lon_deg", "height_m",
                "image_quality", "image_nbytes", "depth_nbytes", "depth_camera_id",
                "depth_unit_m")


def frame_rows(sfmap: SfMap, indices: Sequence[int] | NDArray[np.intp] | None = None
               ) -> list[dict[str, Any]]:
    """One dict per frame (all, or ``indices`` in their order): ids, time, pose (t, q
    w-first), geodetic position, sizes, scores.

    Geodetic fields are None for maps with a ``local`` datum; unknown scores are None.
    """
    f = sfmap.frame_table(None if indices is None else np.asarray(indices, np.intp))
    if sfmap.datum.is_geodetic and len(f):
        lat, lon, h = enu2geodetic(f.t_world_cam, *sfmap.datum.origin, crs=sfmap.datum.crs)
    else:
        lat = lon = h = np.full(len(f), np.nan)
    rows = []
    for i in range(len(f)):
        row: dict[str, Any] = {
            "frame_id": str(f.frame_id[i]), "session_id": str(f.session_id[i]),
            "camera_id": str(f.camera_id[i]), "timestamp_ns": int(f.timestamp_ns[i]),
            "time_system": str(f.time_system[i]),
            **dict(zip(("tx", "ty", "tz"), f.t_world_cam[i].tolist())),
            **dict(zip(("qw", "qx", "qy", "qz"), f.q_world_cam[i].tolist())),
            "lat_deg": _maybe(lat[i]), "lon_deg": _maybe(lon[i]), "height_m": _maybe(h[i]),
            "image_quality": int(f.image_quality[i]), "image_nbytes": int(f.image_nbytes[i]),
            "depth_nbytes": int(f.depth_nbytes[i]),
            "depth_camera_id": str(f.depth_camera_id[i]) or None,
            "depth_unit_m": _maybe(f.depth_unit_m[i]),
        }
        for name, values in sorted(f.scores.items()):
            row[f"score_{name}"] = _maybe(values[i])
        rows.append(row)
    return rows


def _maybe(value: float) -> float | None:
    return None if not np.isfinite(value) else float(value)
