"""Detected regions and their replacement: boxes with scores, non-maximum suppression, the
margin around each box, and the blur or flat fill that replaces the pixels inside.

Boxes are ``(n, 4)`` float arrays ``x0, y0, x1, y1`` in pixels of the image they were found
in (x1, y1 exclusive); scores are in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["Regions", "covered_share", "replace_regions"]


@dataclass(frozen=True)
class Regions:
    """Boxes ``(n, 4)`` and their detection scores ``(n,)``."""

    boxes: NDArray[np.float64]
    scores: NDArray[np.float64]

    @classmethod
    def empty(cls) -> Regions:
        return cls(np.zeros((0, 4)), np.zeros(0))

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def above(self, threshold: float) -> Regions:
        keep = self.scores >= threshold
        return Regions(self.boxes[keep], self.scores[keep])

    def scaled(self, factor: float) -> Regions:
        """The boxes in an image ``factor`` times the size."""
        return Regions(self.boxes * factor, self.scores)

    def suppressed(self, overlap: float = 0.3) -> Regions:
        """Non-maximum suppression: of boxes overlapping by more than ``overlap``
        (intersection over union) the best-scoring one is kept."""
        if len(self) < 2:
            return self
        xywh = np.column_stack([self.boxes[:, :2], self.boxes[:, 2:] - self.boxes[:, :2]])
        kept = np.asarray(cv2.dnn.NMSBoxes(xywh.tolist(), self.scores.tolist(), 0.0, overlap),
                          np.intp).reshape(-1)
        return Regions(self.boxes[kept], self.scores[kept])

    def with_margin(self, margin: float, width: int, height: int) -> NDArray[np.intp]:
        """Integer boxes grown by ``margin`` of their width and height on each side and
        clipped to the image."""
        size = self.boxes[:, 2:] - self.boxes[:, :2]
        grown = np.concatenate([self.boxes[:, :2] - margin * size,
                                self.boxes[:, 2:] + margin * size], axis=1)
        out = np.column_stack([np.floor(grown[:, :2]), np.ceil(grown[:, 2:])])
        out[:, 0::2] = np.clip(out[:, 0::2], 0, width)
        out[:, 1::2] = np.clip(out[:, 1::2], 0, height)
        return out.astype(np.intp)


def replace_regions(pixels: NDArray[np.uint8], boxes: NDArray[np.intp], method: str
                    ) -> NDArray[np.uint8]:
    """A copy of ``pixels`` (grey or RGB) with each integer box replaced: ``"fill"`` by the
    box's mean colour, ``"blur"`` by the box shrunk to at most 4 x 4 cells and smoothed back
    up (no detail finer than a quarter of the box survives, so no face or plate can be read
    or recovered from it). Pixels outside the boxes are untouched."""
    out = pixels.copy()
    for x0, y0, x1, y1 in boxes.tolist():
        if x1 <= x0 or y1 <= y0:
            continue
        patch = out[y0:y1, x0:x1]
        if method == "fill":
            out[y0:y1, x0:x1] = np.mean(patch, axis=(0, 1)).astype(np.uint8)
            continue
        w, h = x1 - x0, y1 - y0
        small = cv2.resize(patch, (min(4, w), min(4, h)), interpolation=cv2.INTER_AREA)
        smooth = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        out[y0:y1, x0:x1] = smooth.reshape(patch.shape)
    return out


def covered_share(box: NDArray[np.float64], covered: NDArray[np.bool_]) -> float:
    """The share of ``box``'s pixels that the mask ``covered`` marks (0 for an empty box)."""
    height, width = covered.shape
    x0, y0, x1, y1 = (round(float(v)) for v in box)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x1 <= x0 or y1 <= y0:
        return 0.0
    return float(covered[y0:y1, x0:x1].mean())
