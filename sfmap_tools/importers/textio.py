"""Small parsers shared by importers: whitespace/comma tables, with errors naming file and line."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .base import SourceError

__all__ = ["IMAGE_SUFFIXES", "read_numeric", "read_table", "read_timed_list", "require_file",
           "safe_id", "timed_images"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise SourceError(f"{path}: {what} not found")
    return path


def read_table(path: Path, separator: str | None = None) -> list[tuple[int, list[str]]]:
    """Non-comment, non-empty lines split into fields, with their 1-based line numbers."""
    require_file(path, "file")
    rows = []
    for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(),
                                  start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in (line.split(separator) if separator else line.split())]
        rows.append((number, fields))
    return rows


def read_numeric(path: Path, columns: int | tuple[int, ...]) -> NDArray[np.float64]:
    """A numeric table whose rows have ``columns`` values (one count or a choice of counts)."""
    allowed = (columns,) if isinstance(columns, int) else columns
    values = []
    for number, fields in read_table(path):
        if len(fields) not in allowed:
            raise SourceError(f"{path}:{number}: expected {' or '.join(map(str, allowed))} "
                               f"values, found {len(fields)}")
        try:
            values.append([float(f) for f in fields])
        except ValueError:
            raise SourceError(f"{path}:{number}: not a number in {' '.join(fields)!r}") from None
    if not values:
        raise SourceError(f"{path}: no data rows")
    widths = {len(v) for v in values}
    if len(widths) > 1:
        raise SourceError(f"{path}: rows have different numbers of values {sorted(widths)}")
    return np.asarray(values)


def read_timed_list(path: Path) -> list[tuple[float, str]]:
    """``(seconds, name)`` rows of a two-column list: TUM's ``rgb.txt``, an ``images.txt``."""
    rows = []
    for number, fields in read_table(path):
        if len(fields) != 2:
            raise SourceError(f"{path}:{number}: expected 'timestamp filename'")
        try:
            rows.append((float(fields[0]), fields[1]))
        except ValueError:
            raise SourceError(f"{path}:{number}: timestamp {fields[0]!r} is not a number"
                              ) from None
    return rows


def timed_images(folder: Path, listings: list[Path]) -> list[tuple[float, Path]] | None:
    """A folder's images with their times in seconds, in time order: from the first of
    ``listings`` that exists (paths relative to the listing's folder), else from file stems
    that are numbers; None when there is no listing and the stems are not numbers."""
    for listing in listings:
        if listing.is_file():
            return sorted((t, listing.parent / name) for t, name in read_timed_list(listing))
    images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    try:
        return sorted((float(p.stem), p) for p in images)
    except ValueError:
        return None


def safe_id(text: str) -> str:
    """An sfmap identifier made from free text (other characters become '-')."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-._") or "frame"
    return cleaned[:128]
