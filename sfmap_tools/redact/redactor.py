"""Redact an image before it is stored: detect the classes asked for, grow each region by the
margin and replace it, and say what was done (the manifest's redaction pass, the counts).

Thresholds are the operating points chosen on the labelled sample of ``../shared`` images
(``benchmarks/redact_bench.py``, RESULTS.md "Redaction"): recall first, since a face or plate
missed is shipped, while a wall blurred by mistake costs little.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from sfmap_format import Redaction, RedactionDetector, RedactionPass, __version__
from sfmap_format.redaction import REDACTION_CLASSES, REDACTION_METHODS
from sfmap_format.writer import now_utc

from .errors import RedactionError
from .regions import Regions, replace_regions

__all__ = ["DEFAULT_THRESHOLDS", "RedactOptions", "Redactor", "parse_classes"]

#: Score thresholds per class (the recall-first points of the benchmark's curves).
DEFAULT_THRESHOLDS: dict[str, float] = {"faces": 0.2, "plates": 0.1}
DEFAULT_MARGIN = 0.15


class Detector(Protocol):
    card: dict[str, str]

    def detect(self, pixels: NDArray[np.uint8], threshold: float = 0.0) -> Regions: ...


def parse_classes(text: str) -> tuple[str, ...]:
    """``"faces,plates"`` -> the classes in registry order; an unknown name is an error."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in REDACTION_CLASSES]
    if unknown or not names:
        raise RedactionError(f"redaction classes {text!r}: use one or more of "
                             f"{', '.join(REDACTION_CLASSES)}, separated by commas")
    return tuple(c for c in REDACTION_CLASSES if c in names)


@dataclass(frozen=True)
class RedactOptions:
    """What to redact and how: ``classes`` (faces, plates), ``method`` (blur or fill),
    ``margin`` (share of a region's size added on each side) and per-class score
    ``thresholds`` (the defaults for those not given)."""

    classes: tuple[str, ...] = REDACTION_CLASSES
    method: str = "blur"
    margin: float = DEFAULT_MARGIN
    thresholds: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.classes or any(c not in REDACTION_CLASSES for c in self.classes):
            raise RedactionError(f"redaction classes {list(self.classes)}: use one or more of "
                                 f"{', '.join(REDACTION_CLASSES)}")
        if self.method not in REDACTION_METHODS:
            raise RedactionError(f"redaction method {self.method!r} is not one of "
                                 f"{', '.join(REDACTION_METHODS)}")
        if not 0.0 <= self.margin <= 1.0:
            raise RedactionError(f"redaction margin {self.margin} is not in [0, 1]")
        for name, value in self.thresholds.items():
            if name not in self.classes or not 0.0 <= value <= 1.0:
                raise RedactionError(f"threshold {name}={value}: a class being redacted and "
                                     "a score in [0, 1]")

    def threshold(self, name: str) -> float:
        return self.thresholds.get(name, DEFAULT_THRESHOLDS[name])


def _detector(name: str) -> Detector:
    if name == "faces":
        from .faces import CenterFace
        return CenterFace()
    from .plates import PlateTexture
    return PlateTexture()


class Redactor:
    """Redacts images as ``options`` say; detectors are loaded once, when made."""

    def __init__(self, options: RedactOptions) -> None:
        self.options = options
        self._detectors = {name: _detector(name) for name in options.classes}

    def detect(self, pixels: NDArray[np.uint8]) -> dict[str, Regions]:
        """The regions of each class above its threshold."""
        return {name: detector.detect(pixels, self.options.threshold(name))
                for name, detector in self._detectors.items()}

    def redact(self, pixels: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], dict[str, int]]:
        """``pixels`` with every region found replaced, and the count per class (the same
        array when nothing was found)."""
        found = self.detect(pixels)
        counts = {name: len(regions) for name, regions in found.items()}
        if not any(counts.values()):
            return pixels, counts
        height, width = pixels.shape[:2]
        boxes = np.concatenate([r.with_margin(self.options.margin, width, height)
                                for r in found.values()])
        return replace_regions(pixels, boxes, self.options.method), counts

    def record(self) -> Redaction:
        """The manifest's record of this redaction, one pass (REDACT-1, REDACT-2)."""
        detectors = tuple(
            RedactionDetector(redaction_class=name, name=d.card["name"],
                              version=d.card["version"], weights_sha256=d.card["weights_sha256"],
                              threshold=self.options.threshold(name))
            for name, d in self._detectors.items())
        return Redaction(passes=(RedactionPass(
            classes=self.options.classes, method=self.options.method, margin=self.options.margin,
            detectors=detectors, time_utc=now_utc(), tool="sfmap", tool_version=__version__),))
