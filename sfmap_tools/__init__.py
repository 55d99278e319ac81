"""sfmap_tools: everything built on the sfmap format (importers, map tools, localizer, CLI).

Importing the package is cheap (the format and its libraries load on first use), so the
``sfmap`` launcher can set up its signal handling before anything heavy is imported.
"""

__all__ = ["__version__"]


def __getattr__(name: str) -> object:
    if name == "__version__":
        from sfmap_format import __version__

        return __version__
    raise AttributeError(f"module 'sfmap_tools' has no attribute {name!r}")
