"""Update policies of ``sfmap merge`` / ``sparsify``: which frame wins where views overlap.

A policy gives every incoming frame a score; a new frame replaces the map frames it is
co-visible with only when its score is strictly higher than all of theirs.

- ``incremental``: every score equal, so nothing is ever replaced and the map only grows where
  new viewpoints appear.
- ``freshness``: the score is the frame's *session* start time (earliest frame time of the
  session), so a newer session replaces an older one where the road is driven again, while
  frames of one session never replace each other.
- ``score:NAME`` (``score:NAME:max`` / ``score:NAME:min``): a stored per-frame score. The
  direction defaults to the spec's meaning for well-known scores (``uncertainty`` and
  ``dynamic_ratio``: lower wins; ``freshness``: higher wins) and to "higher wins" otherwise. A
  frame without the score ranks below every frame that has it.
- a Python callable ``(FrameInfo) -> float`` (API only), for custom scores.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["FrameInfo", "Policy", "parse_policy"]

LOWER_IS_BETTER = {"uncertainty", "dynamic_ratio"}


@dataclass(frozen=True)
class FrameInfo:
    """What a policy may look at for one incoming frame."""

    frame_id: str
    session_id: str
    timestamp_ns: int
    session_start_ns: int
    scores: dict[str, float]
    input_index: int


@dataclass(frozen=True)
class Policy:
    name: str
    score: Callable[[FrameInfo], float]


def _stored_score(name: str, higher_wins: bool) -> Callable[[FrameInfo], float]:
    def score(frame: FrameInfo) -> float:
        value = frame.scores.get(name, math.nan)
        if value is None or math.isnan(value):
            return -math.inf
        return value if higher_wins else -value
    return score


def parse_policy(text: str | Callable[[FrameInfo], float]) -> Policy:
    """A policy from its CLI spelling (see the module docstring) or a callable."""
    if callable(text):
        return Policy(getattr(text, "__name__", "custom"), text)
    if text == "incremental":
        return Policy(text, lambda frame: 0.0)
    if text == "freshness":
        return Policy(text, lambda frame: float(frame.session_start_ns))
    if text.startswith("score:"):
        parts = text.split(":")
        if len(parts) not in (2, 3) or not parts[1] or (len(parts) == 3 and
                                                         parts[2] not in ("max", "min")):
            raise ValueError(f"policy {text!r}: expected score:NAME, score:NAME:max or "
                             "score:NAME:min")
        name = parts[1]
        higher = parts[2] == "max" if len(parts) == 3 else name not in LOWER_IS_BETTER
        return Policy(text, _stored_score(name, higher))
    raise ValueError(f"unknown policy {text!r}; use incremental, freshness or score:NAME")
