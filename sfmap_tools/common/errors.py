"""The one root of every error the tools raise on purpose, and its usage branch.

:class:`ToolError` is an :class:`~sfmap_format.errors.SfmapError` (one ``except`` catches the
format's and the tools' errors) and a :class:`ValueError` (as the tools' errors always were).
The ``sfmap`` command maps :class:`ToolUsageError` (a request that cannot be carried out as
given: a missing choice, options that contradict) to exit code 2 and every other
:class:`ToolError` to exit code 1, printing one line without a traceback.
"""

from __future__ import annotations

from sfmap_format.errors import SfmapError

__all__ = ["SourceError", "ToolError", "ToolUsageError"]


class ToolError(SfmapError, ValueError):
    """Root of the errors of sfmap_tools; the message says what failed and the way out."""

    def __init__(self, *args: object) -> None:
        Exception.__init__(self, *args)
        self.requirement = self.location = self.path = None

    def __str__(self) -> str:
        return Exception.__str__(self)


class ToolUsageError(ToolError):
    """The request cannot be carried out as given (the CLI's exit code 2)."""


class SourceError(ToolError):
    """The source cannot be imported (missing file, unparseable content); names the file."""
