"""Geo-referencing (above :mod:`sfmap_tools.common`): GNSS fixes (:mod:`.gnss`), the weighted
similarity fit of a trajectory to them (:mod:`.estimate`), what the fixes' geometry can
constrain (:mod:`.fix_geometry`) and the horizontal plane of a world frame
(:mod:`.horizontal`).

The names of :mod:`.estimate` are importable from here (``sfmap_tools.georef`` was one module
before the layers).
"""

from .estimate import (
    GeorefError,
    GeorefOptions,
    GeorefResult,
    Similarity,
    estimate_georef,
    fit_similarity,
    georef_map,
    moved_frame,
)

__all__ = ["GeorefError", "GeorefOptions", "GeorefResult", "Similarity", "estimate_georef",
           "fit_similarity", "georef_map", "moved_frame"]
