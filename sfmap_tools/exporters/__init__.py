"""Exporters: a map written back in the formats other tools read (``sfmap export``).

``colmap`` (:mod:`.colmap`): a sparse model (text or binary) with the images and points
lifted from the depth grids; ``geojson``: one point per frame for GIS tools
(:func:`sfmap_tools.common.geojson.frames_geojson`). Each export reports what the target
format could not carry, with counts.
"""

from .colmap import ColmapExport, export_colmap

__all__ = ["EXPORT_FORMATS", "ColmapExport", "export_colmap"]

#: What ``sfmap export --to`` writes.
EXPORT_FORMATS = ("colmap", "geojson")
