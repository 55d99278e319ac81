"""The localizer: coarse retrieval (single frame, SAS), matching, PnP and the factor graph.

:func:`open_localizer` opens a map file or a tile-set manifest (local or ``http(s)://``) with
the localizer made for it: :class:`Localizer` or :class:`~.tiles.TiledLocalizer`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from sfmap_format.tiles import is_tileset_path

from .config import (
    STATUSES,
    LocalizerConfig,
    LocalizerError,
    LocalizerWarning,
    check_config,
)
from .localizer import LocalizationResult, Localizer, Track
from .tiles import TiledLocalizer

__all__ = ["STATUSES", "LocalizationResult", "Localizer", "LocalizerConfig", "LocalizerError",
           "LocalizerWarning", "TiledLocalizer", "Track", "check_config", "open_localizer"]


def open_localizer(path: str | os.PathLike[str], config: LocalizerConfig = LocalizerConfig(),
                   **tiled: Any) -> Localizer:
    """The localizer for ``path``: a :class:`TiledLocalizer` over a tile-set manifest
    (``*.sfmap-tiles.json``, a file or a URL; ``tiled`` are its options, e.g. ``cache_dir``),
    else a :class:`Localizer` over the map file."""
    if is_tileset_path(path):
        return TiledLocalizer.open(path, config, **tiled)
    if tiled:
        raise LocalizerError(f"{', '.join(tiled)}: options of a tile set, and {path} is a map")
    return Localizer.from_map(Path(path), config)
