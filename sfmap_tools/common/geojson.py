"""GeoJSON export of a map's frames (RFC 7946: WGS 84 longitude, latitude[, height]), for QGIS
or geojson.io: one Point feature per frame with its id, session, time, heading and storage."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfmap_format import SfMap
from sfmap_format.geodesy import enu2geodetic

__all__ = ["frames_geojson"]


def frames_geojson(sfmap: SfMap, indices: Sequence[int] | NDArray[np.intp] | None = None
                   ) -> dict[str, Any]:
    """A FeatureCollection of the frames (all, or ``indices`` in their order); refuses maps
    without geo-reference."""
    if not sfmap.datum.is_geodetic:
        raise ValueError(f"{sfmap.path}: datum is 'local'; GeoJSON needs a geo-referenced map "
                         "(sfmap georef)")
    frames = sfmap.frame_table(None if indices is None else np.asarray(indices, np.intp))
    lat, lon, h = enu2geodetic(frames.t_world_cam, *sfmap.datum.origin, crs=sfmap.datum.crs)
    axes = frames.T_world_cam[:, :3, 2]
    heading = (np.degrees(np.arctan2(axes[:, 0], axes[:, 1])) + 360.0) % 360.0
    features = []
    for i in range(len(frames)):
        features.append({
            "type": "Feature",
            "geometry": {"type": "Point",
                         "coordinates": [round(float(lon[i]), 9), round(float(lat[i]), 9),
                                         round(float(h[i]), 3)]},
            "properties": {
                "frame_id": str(frames.frame_id[i]), "session_id": str(frames.session_id[i]),
                "timestamp_ns": int(frames.timestamp_ns[i]),
                "time_system": str(frames.time_system[i]),
                "heading_deg": round(float(heading[i]), 2),
                "image_bytes": int(frames.image_nbytes[i]),
                "depth_bytes": int(frames.depth_nbytes[i]),
                **{f"score_{k}": (None if np.isnan(v[i]) else float(v[i]))
                   for k, v in frames.scores.items()}}})
    return {"type": "FeatureCollection", "name": sfmap.path.name, "features": features}
