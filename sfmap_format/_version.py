"""Version of the sfmap_format library (the writer version recorded in every manifest)."""

__version__ = "0.1.0"
