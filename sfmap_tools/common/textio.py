"""Small parsers shared by importers: whitespace/comma tables, with errors naming file and line."""

from __future__ import annotations

import re
import stat
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np
from numpy.typing import NDArray

from .errors import SourceError

__all__ = ["IMAGE_SUFFIXES", "PHOTO_SUFFIXES", "contained", "frame_number_times", "image_files",
           "images_under", "leaves_folder", "listed_file", "numbered_frames", "read_numeric",
           "read_table", "read_timed_list", "require_file", "safe_id", "timed_images"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
#: What photogrammetry tools take as photos (SfM sources whose paths are another machine's).
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".tif", ".tiff")


def require_file(path: Path, what: str) -> Path:
    """``path`` if it is a regular file (a FIFO or a device would block a read forever)."""
    try:
        mode = path.stat().st_mode
    except (OSError, ValueError):  # ValueError: a NUL byte in the name
        raise SourceError(f"{path}: {what} not found") from None
    if not stat.S_ISREG(mode):
        raise SourceError(f"{path}: {what} is not a regular file (a folder, FIFO or device); "
                          "sources are read from plain files")
    return path


def contained(root: Path, name: str, what: str) -> Path:
    """``root / name`` for a path a source file names, refused when it leaves ``root``.

    A source folder is untrusted: a listing that names ``/etc/passwd`` or ``../../secret``
    would copy that file into the map. Paths are relative to ``root``, without ``..``.
    """
    if not isinstance(name, str) or not name or "\0" in name:
        raise SourceError(f"{root}: {what} {name!r} is not a file name")
    if leaves_folder(name):
        raise SourceError(f"{root}: {what} {name!r} points outside the source folder; name "
                          "files relative to it (copy or link the file into the folder)")
    return root / PurePosixPath(name)


def leaves_folder(name: str) -> bool:
    """Whether a listed name would point outside the folder it is relative to: absolute (POSIX
    or Windows), a drive letter, or a ``..`` component."""
    posix, windows = PurePosixPath(name), PureWindowsPath(name)
    return (posix.is_absolute() or windows.is_absolute() or bool(windows.drive)
            or ".." in posix.parts or ".." in windows.parts)


def listed_file(path: Path) -> bool:
    """Whether ``path``, built from a name a source lists, is a regular file. A name the
    system cannot even look up (longer than a file name may be, a NUL byte in it) is not one,
    rather than an OSError or ValueError out of ``Path.is_file``."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def image_files(folder: Path) -> list[Path]:
    """The JPEG and PNG regular files in ``folder``, in name order (FIFOs and folders skipped)."""
    return sorted(p for p in folder.iterdir()
                  if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def images_under(roots: list[Path], by_stem: bool = False) -> dict[str, Path]:
    """Photo files anywhere under ``roots`` by file name (or name without extension), the
    first root that has a name winning: how sources that record the capture machine's paths
    (Meshroom, Metashape) find their photos here."""
    index: dict[str, Path] = {}
    for root in reversed(roots):
        index.update({(p.stem if by_stem else p.name): p for p in sorted(root.rglob("*"))
                      if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file()})
    return index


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


#: Frame rate assumed for KITTI-style numbered frames without a ``times.txt``.
NUMBERED_FRAME_HZ = 10.0
#: Stems of at most this many digits, zero-padded to one width, are frame numbers, not times.
_FRAME_NUMBER_DIGITS = 6


def numbered_frames(stems: list[str]) -> list[int] | None:
    """Frame numbers of KITTI-style names (``000001``: digits only, one width of at most six
    digits), or None when the stems are not such numbers (e.g. times in s or ns)."""
    if not stems or not all(s.isascii() and s.isdigit() for s in stems):
        return None
    widths = {len(s) for s in stems}
    if len(widths) != 1 or widths.pop() > _FRAME_NUMBER_DIGITS:
        return None
    return [int(s) for s in stems]


def frame_number_times(numbers: list[int], times_file: Path | None
                       ) -> tuple[NDArray[np.float64], list[str]]:
    """Seconds of numbered frames: row ``n`` of ``times_file`` (KITTI's ``times.txt``) for
    frame ``n`` when there is one, else ``n / 10 Hz``, with a warning."""
    index = np.asarray(numbers, np.int64)
    if times_file is not None and times_file.is_file():
        times = read_numeric(times_file, (1, 13))[:, 0]
        if len(index) and index.max() >= len(times):
            raise SourceError(f"{times_file}: {len(times)} times, but frame {index.max()} "
                              "needs one per frame number")
        return times[index], []
    warning = (f"numbered frames without a times.txt: frame n is timed n x "
               f"{1 / NUMBERED_FRAME_HZ:g} s ({NUMBERED_FRAME_HZ:g} Hz, KITTI's rate)")
    return index / NUMBERED_FRAME_HZ, [warning]


def timed_images(folder: Path, listings: list[Path]
                 ) -> tuple[list[tuple[float, Path]] | None, list[str]]:
    """A folder's images with their times in seconds, in time order, and warnings.

    One rule for every importer and the localizer: the first of ``listings`` that exists
    (``timestamp path`` rows, paths relative to the listing); else KITTI-style numbered frames
    (``000042.png``) timed by ``times.txt`` in the folder or its parent, or at 10 Hz with a
    warning; else stems that are numbers, read as seconds. None when nothing applies.
    """
    for listing in listings:
        if listing.is_file():
            return sorted((t, contained(listing.parent, name, f"{listing.name} entry"))
                          for t, name in read_timed_list(listing)), []
    images = image_files(folder)
    numbers = numbered_frames([p.stem for p in images])
    if numbers is not None:
        times_file = next((f for f in (folder / "times.txt", folder.parent / "times.txt")
                           if f.is_file()), None)
        seconds, warnings = frame_number_times(numbers, times_file)
        return sorted(zip(seconds.tolist(), images)), [f"{folder}: {w}" for w in warnings]
    try:
        return sorted((float(p.stem), p) for p in images), []
    except ValueError:
        return None, []


def safe_id(text: str) -> str:
    """An sfmap identifier made from free text (other characters become '-')."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-._") or "frame"
    return cleaned[:128]
