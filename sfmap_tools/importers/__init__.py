"""The importers: one module per source format, each turning a source folder into posed frames
(:class:`~sfmap_tools.importers.base.ImportedDataset`); :func:`sfmap_tools.build.build`
writes a map from any of them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from . import colmap, generic, kapture, kitti, sfloc, tum
from .base import BuildSummary, MissingDatumError, SourceError

__all__ = ["IMPORTERS", "BuildSummary", "MissingDatumError", "SourceError", "detect_format"]

#: Importer modules by format name, in auto-detection order.
IMPORTERS: dict[str, Any] = {"generic": generic, "kitti": kitti, "tum": tum, "colmap": colmap,
                             "kapture": kapture, "sfloc": sfloc}


def detect_format(source: Path) -> str:
    """The one importer whose layout ``source`` matches; refuses none or several."""
    matches = [name for name, module in IMPORTERS.items() if module.detect(source)]
    if len(matches) != 1:
        found = ", ".join(matches) or "none"
        raise SourceError(f"{source}: cannot tell the format (matches: {found}); pass --format "
                           f"({', '.join(IMPORTERS)})")
    return matches[0]


def __getattr__(name: str) -> Any:
    """``sfmap_tools.importers.build``, the old home of :func:`sfmap_tools.build.build`."""
    if name == "build":
        import importlib
        import warnings

        warnings.warn("sfmap_tools.importers.build moved to sfmap_tools.build.build (the old "
                      "path goes in the next minor release)", DeprecationWarning, stacklevel=2)
        return importlib.import_module("sfmap_tools.build").build
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
