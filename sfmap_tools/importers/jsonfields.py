"""Reading the values of JSON-based sources (nerfstudio, OpenSfM, Meshroom) with errors that
name the record and field."""

from __future__ import annotations

import math
from typing import Any

from sfmap_format import Camera, FormatError

from .base import SourceError

__all__ = ["json_number", "source_camera"]


def json_number(values: dict[str, Any], key: str, where: str,
                default: float | None = None) -> float:
    """``values[key]`` as a finite float (``default`` when absent); a :class:`SourceError`
    naming ``where`` and ``key`` otherwise (a boolean is not a number)."""
    value = values.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            not math.isfinite(value):
        raise SourceError(f"{where}: {key} is missing or not a number")
    return float(value)


def source_camera(where: str, camera_id: str, model: str, width: int, height: int,
                  params: tuple[float, ...]) -> Camera:
    """The camera, or a :class:`SourceError` naming ``where`` when the values are not one."""
    try:
        return Camera(camera_id=camera_id, model=model, width=width, height=height,
                      params=params)
    except FormatError as exc:
        raise SourceError(f"{where}: {exc}") from None
