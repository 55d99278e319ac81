"""sfmap_tools: everything built on the sfmap format (importers, map tools, localizer, CLI)."""

from sfmap_format import __version__

__all__ = ["__version__"]
