"""The provenance entry a tool appends to a map it derives from another (spec PROV)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sfmap_format import ProvenanceEntry, SfMap, __version__
from sfmap_format.writer import now_utc

__all__ = ["derived_from"]


def derived_from(operation: str, source: Path, sfmap: SfMap, parameters: dict[str, Any],
                 result: dict[str, Any]) -> ProvenanceEntry:
    """``sfmap <operation>`` made the map from ``sfmap`` (read at ``source``) with these
    parameters and this result, now."""
    return ProvenanceEntry(operation=operation, time_utc=now_utc(), tool=f"sfmap {operation}",
                           tool_version=__version__,
                           inputs=({"path": str(source), "map_id": sfmap.map_id},),
                           parameters=parameters, result=result)
