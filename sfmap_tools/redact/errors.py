"""The error redaction raises (the lowest layer of sfmap_tools: it knows only the format)."""

from __future__ import annotations

from sfmap_format.errors import SfmapError

__all__ = ["RedactionError"]


class RedactionError(SfmapError, ValueError):
    """Redaction cannot run as asked (a detector's weights are missing, an option is out of
    range); the message says how to fix it. The ``sfmap`` command exits 1 on it."""
