"""Questions put to maps (above :mod:`sfmap_tools.curate` and :mod:`sfmap_tools.describe`):
frames by place, time, heading, session and score, and subsets of them (:mod:`.frames`);
images out of a map (:mod:`.extract`).

The names of :mod:`.frames` are importable from here (``sfmap_tools.query`` was one module
before the layers).
"""

from .frames import (
    FrameQuery,
    QueryError,
    QueryResult,
    ScoreFilter,
    SubsetSummary,
    TileHit,
    headings_deg,
    parse_score,
    parse_time,
    query,
    query_tileset,
    subset,
    subset_tileset,
)

__all__ = ["FrameQuery", "QueryError", "QueryResult", "ScoreFilter", "SubsetSummary", "TileHit",
           "headings_deg", "parse_score", "parse_time", "query", "query_tileset", "subset",
           "subset_tileset"]
