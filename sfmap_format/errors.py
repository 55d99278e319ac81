"""Exceptions and warnings raised by :mod:`sfmap_format`.

Every error derives from :class:`SfmapError` and also from the built-in exception a caller
would naturally catch (``ValueError`` for bad content, ``FileNotFoundError`` for a missing
file), so ``except ValueError`` keeps working for code that knows nothing of sfmap.
Errors carry a ``requirement`` id from the spec (e.g. ``"POSE-2"``) and a ``location``
(``"frames/q_world_cam[12]"``) where they apply.
"""

from __future__ import annotations

__all__ = [
    "FormatError",
    "IntegrityError",
    "MapNotFoundError",
    "NewerMinorVersionWarning",
    "NotAnSfmapFileError",
    "RemoteError",
    "SfmapError",
    "SfmapWarning",
    "TargetExistsError",
    "UnsafeContainerError",
    "UnsupportedExtensionError",
    "UnsupportedVersionError",
]


class SfmapError(Exception):
    """Root of every error raised by sfmap_format."""

    def __init__(self, message: str, *, requirement: str | None = None,
                 location: str | None = None, path: str | None = None) -> None:
        self.requirement = requirement
        self.location = location
        self.path = path
        super().__init__(message)

    def __str__(self) -> str:
        parts = []
        if self.path:
            parts.append(str(self.path))
        if self.location:
            parts.append(self.location)
        prefix = ": ".join(parts)
        req = f" [{self.requirement}]" if self.requirement else ""
        message = super().__str__()
        return f"{prefix}: {message}{req}" if prefix else f"{message}{req}"


class NotAnSfmapFileError(SfmapError, ValueError):
    """The file is neither an sfmap HDF5 nor an sfmap zip container."""


class MapNotFoundError(SfmapError, FileNotFoundError):
    """The map file does not exist."""


class FormatError(SfmapError, ValueError):
    """The file is an sfmap container but its content breaks a requirement of the spec."""


class UnsupportedVersionError(FormatError):
    """The file's major format version is not one this library implements."""


class UnsupportedExtensionError(FormatError):
    """The file uses an extension marked ``must_understand`` that this library does not know."""


class IntegrityError(FormatError):
    """A stored checksum does not match the content it protects."""


class UnsafeContainerError(FormatError):
    """A container member is unsafe to read (path traversal, decompression bomb, oversize)."""


class TargetExistsError(SfmapError, FileExistsError):
    """The output path exists and overwriting was not requested."""


class RemoteError(SfmapError, OSError):
    """A remote tile set or tile could not be read (network, server, store or size
    problem)."""


class SfmapWarning(UserWarning):
    """Root of every warning emitted by sfmap_format."""


class NewerMinorVersionWarning(SfmapWarning):
    """The file has a newer minor version than this library; unknown optional content is kept."""
