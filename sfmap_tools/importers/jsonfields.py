"""Reading the values of JSON-based sources (nerfstudio, OpenSfM, Meshroom) with errors that
name the record and field."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from sfmap_format import Camera, FormatError

from .base import SourceError

__all__ = ["MAX_JSON_BYTES", "json_mentions", "json_number", "read_json", "source_camera"]

#: JSON sources larger than this are refused before parsing.
MAX_JSON_BYTES = 512 << 20
#: How much of a file format detection reads.
_DETECT_BYTES = 64 << 10


def read_json(path: Path) -> Any:
    """The parsed file; a :class:`SourceError` naming it when it is missing, larger than
    :data:`MAX_JSON_BYTES` or not JSON."""
    if not path.is_file():
        raise SourceError(f"{path}: no such file")
    if path.stat().st_size > MAX_JSON_BYTES:
        raise SourceError(f"{path}: larger than {MAX_JSON_BYTES >> 20} MB")
    try:
        return json.loads(path.read_bytes())
    except (ValueError, RecursionError) as exc:
        raise SourceError(f"{path}: not JSON ({str(exc)[:200]})") from None


def json_mentions(path: Path, key: str) -> bool:
    """Whether ``path`` is a file whose start is a JSON object naming ``key`` (detection
    without parsing a file of possibly hundreds of MB that ``load`` parses anyway)."""
    if not path.is_file():
        return False
    with open(path, "rb") as handle:
        head = handle.read(_DETECT_BYTES)
    return head.lstrip().startswith(b"{") and f'"{key}"'.encode() in head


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
