"""Licence plates, found by their texture: a row of dark characters on a light plate.

No licence-plate network with a permissive licence ships in a wheel this project may depend
on, so plates are found the way classic number-plate readers localise them, with OpenCV
morphology, at three scales: the black-hat transform keeps strokes darker than their
surroundings, their horizontal gradient is normalised by the gradient around it (a plate in
a car's shadow counts as much as one in the sun) and closed into blobs the size of a
character row, and a blob whose box has a plate's proportions (2 to 7 times as wide as high,
at most 90 x 24 pixels at its scale), is at least a third filled and holds dense strokes
becomes a candidate. Its score in [0, 1] grows with the stroke density and the contrast
between the characters and the plate. It finds more than plates (window bars, signs, text,
foliage): the threshold trades recall for the image area blurred, measured in
``benchmarks/redact_bench.py``.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from .regions import Regions

__all__ = ["PLATE_TEXTURE", "PlateTexture"]

PLATE_TEXTURE = {
    "name": "plate-texture",
    "version": "2",
    "licence": "the project's own (OpenCV morphology, no learned weights)",
    # No weights: the digest names the parameters, so another tuning is another identity.
    "weights_sha256": "",
}
#: Image scales searched: plates 12-60 px wide at 1, larger ones at 1/2 and 1/4.
SCALES = (1.0, 0.5, 0.25)
MIN_WIDTH, MIN_HEIGHT = 12, 5
MAX_WIDTH, MAX_HEIGHT = 90, 24
ASPECT = (2.0, 7.0)
MIN_FILL = 0.35
#: The neighbourhood (pixels a side) whose mean gradient normalises each pixel's.
LOCAL = 64


def _parameters_digest() -> str:
    import hashlib

    text = repr((SCALES, MIN_WIDTH, MIN_HEIGHT, MAX_WIDTH, MAX_HEIGHT, ASPECT, MIN_FILL, LOCAL,
                 PLATE_TEXTURE["version"]))
    return hashlib.sha256(text.encode()).hexdigest()


PLATE_TEXTURE["weights_sha256"] = _parameters_digest()


def _candidates(grey: NDArray[np.uint8]) -> Regions:
    """Plate-like blobs of one scale, with their scores."""
    strokes = cv2.morphologyEx(grey, cv2.MORPH_BLACKHAT,
                               cv2.getStructuringElement(cv2.MORPH_RECT, (13, 5)))
    gradient = np.abs(cv2.Sobel(strokes, cv2.CV_32F, 1, 0, ksize=3))
    around = cv2.blur(gradient, (LOCAL, LOCAL)) * 6 + float(np.percentile(gradient, 90)) + 1
    gradient = np.clip(gradient / around, 0, 1)
    blobs = cv2.morphologyEx(cv2.GaussianBlur(gradient, (5, 5), 0), cv2.MORPH_CLOSE,
                             cv2.getStructuringElement(cv2.MORPH_RECT, (15, 3)))
    mask = (blobs > 0.25).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    _, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    x, y, w, h, area = (stats[1:, i] for i in range(5))
    keep = ((w >= MIN_WIDTH) & (h >= MIN_HEIGHT) & (w <= MAX_WIDTH) & (h <= MAX_HEIGHT)
            & (w >= ASPECT[0] * h) & (w <= ASPECT[1] * h) & (area >= MIN_FILL * w * h))
    boxes, scores = [], []
    for bx, by, bw, bh in zip(x[keep], y[keep], w[keep], h[keep]):
        density = float(gradient[by:by + bh, bx:bx + bw].mean())
        patch = grey[by:by + bh, bx:bx + bw]
        contrast = (float(np.percentile(patch, 90)) - float(np.percentile(patch, 10))) / 255.0
        boxes.append((bx, by, bx + bw, by + bh))
        scores.append(min(1.0, 2.0 * density) * min(1.0, 2.0 * contrast))
    if not boxes:
        return Regions.empty()
    return Regions(np.asarray(boxes, np.float64), np.asarray(scores, np.float64))


class PlateTexture:
    """``detect(pixels)`` -> plate-like regions of a grey or RGB image, scores in [0, 1]."""

    card = PLATE_TEXTURE

    def detect(self, pixels: NDArray[np.uint8], threshold: float = 0.0) -> Regions:
        grey = pixels if pixels.ndim == 2 else np.asarray(
            cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY), np.uint8)
        found: list[Regions] = []
        for scale in SCALES:
            scaled = grey if scale == 1.0 else np.asarray(cv2.resize(
                grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA), np.uint8)
            if min(scaled.shape) < 2 * MIN_HEIGHT:
                continue
            found.append(_candidates(scaled).scaled(1.0 / scale))
        regions = Regions(np.concatenate([r.boxes for r in found]) if found else np.zeros((0, 4)),
                          np.concatenate([r.scores for r in found]) if found else np.zeros(0))
        return regions.above(threshold).suppressed(0.3)
