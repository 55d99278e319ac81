"""Exporters: a map written back in the formats other tools read (``sfmap export``).

``colmap`` (:mod:`.colmap`): a sparse model (text or binary) with the images and points
lifted from the depth grids; ``kapture`` (:mod:`.kapture`): sensors, trajectories, camera
records, images and GNSS from the datum; ``nerfstudio`` (:mod:`.nerfstudio`):
``transforms.json`` with the images and depth; ``geojson``: one point per frame for GIS tools
(:func:`sfmap_tools.common.geojson.frames_geojson`). Each export reports what the target
format could not carry, with counts.
"""

from .colmap import ColmapExport, export_colmap
from .kapture import KaptureExport, export_kapture
from .nerfstudio import NerfstudioExport, export_nerfstudio

__all__ = ["EXPORT_FORMATS", "ColmapExport", "KaptureExport", "NerfstudioExport",
           "export_colmap", "export_kapture", "export_nerfstudio"]

#: What ``sfmap export --to`` writes.
EXPORT_FORMATS = ("colmap", "kapture", "nerfstudio", "geojson")
