"""The importers: one module per source format, each turning a source folder into posed frames
(:class:`~sfmap_tools.importers.base.ImportedDataset`); :func:`sfmap_tools.build.build`
writes a map from any of them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from typing import Any

from ..common.errors import ToolUsageError
from . import (
    colmap,
    generic,
    kapture,
    kitti,
    meshroom,
    metashape,
    nerfstudio,
    opensfm,
    orbslam,
    record3d,
    sfloc,
    stray,
    tum,
)
from .base import BuildSummary, Importer, MissingDatumError, SourceError

__all__ = ["IMPORTERS", "BuildSummary", "Importer", "MissingDatumError", "SourceError",
           "detect_format", "importer_options"]

#: Importer modules by format name, in auto-detection order (each an :class:`Importer`).
IMPORTERS: dict[str, Importer] = {"generic": generic, "kitti": kitti, "tum": tum,
                                  "colmap": colmap, "kapture": kapture, "sfloc": sfloc,
                                  "nerfstudio": nerfstudio, "opensfm": opensfm,
                                  "meshroom": meshroom, "record3d": record3d, "stray": stray,
                                  "orbslam": orbslam, "metashape": metashape}


def importer_options(name: str, given: Any = None) -> Any:
    """The format's ``Options``: ``given`` itself, built from a mapping of its field names,
    or the defaults; a :class:`ToolUsageError` names the options a format takes when a
    mapping has others (a typo is an error, not an option ignored)."""
    kind = IMPORTERS[name].Options
    if given is None or isinstance(given, kind):
        return given if given is not None else kind()
    if not isinstance(given, Mapping):
        raise ToolUsageError(f"{name} options must be {kind.__module__}.Options or a mapping, "
                             f"not {type(given).__name__}")
    known = {f.name for f in fields(kind)}
    unknown = sorted(set(given) - known)
    if unknown:
        raise ToolUsageError(f"the {name} importer takes {', '.join(sorted(known))}; not "
                             f"{', '.join(unknown)}")
    return kind(**given)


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
