"""What was redacted in a map's images (spec REDACT, since 1.5).

A map whose faces and licence plates were replaced before encoding says so: the manifest's
``redaction`` object lists the classes and, for each redaction pass, the detector (name,
version, weights digest, threshold), the replacement (blur or flat fill) and the margin; the
frame table has one int32 column ``frames/redaction/<class>`` per class, the regions replaced
in that frame's image, or -1 where the image was never examined for the class (a frame merged
in from a map that was not redacted).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from ._json import Fields, brief
from .errors import FormatError

__all__ = ["NOT_EXAMINED", "REDACTION_CLASSES", "REDACTION_METHODS", "Redaction",
           "RedactionDetector", "RedactionPass", "merge_redactions"]

#: The class registry, in registry order (a newer minor version may add classes).
REDACTION_CLASSES = ("faces", "plates")
REDACTION_METHODS = ("blur", "fill")
#: A frame's count for a class its image was never examined for.
NOT_EXAMINED = -1


def _classes(f: Fields, key: str, strict: bool) -> tuple[str, ...]:
    names = f.str_list(key, unique=True)
    unknown = [n for n in names if n not in REDACTION_CLASSES]
    if unknown and strict:
        raise f.error(key, f"unknown redaction class(es) {brief(unknown)}; this version knows "
                      f"{', '.join(REDACTION_CLASSES)}")
    return tuple(names)


@dataclass(frozen=True, kw_only=True)
class RedactionDetector:
    """The detector that found one class's regions: its identity and the score threshold."""

    redaction_class: str
    name: str
    version: str
    weights_sha256: str
    threshold: float

    def to_dict(self) -> dict[str, Any]:
        return {"class": self.redaction_class, "name": self.name, "version": self.version,
                "weights_sha256": self.weights_sha256, "threshold": self.threshold}

    @classmethod
    def from_dict(cls, data: Any, location: str, strict: bool = True) -> RedactionDetector:
        f = Fields(data, location, "REDACT-2", strict)
        detector = cls(redaction_class=f.str("class"), name=f.str("name"),
                       version=f.str("version"), weights_sha256=f.str("weights_sha256"),
                       threshold=f.float("threshold"))
        f.done()
        return detector


@dataclass(frozen=True, kw_only=True)
class RedactionPass:
    """One redaction of a map's images: the classes, how regions were replaced and the
    detectors that found them; ``margin`` is the share of a region's width and height added
    on each side before replacing it."""

    classes: tuple[str, ...]
    method: str
    margin: float
    detectors: tuple[RedactionDetector, ...]
    time_utc: str
    tool: str
    tool_version: str

    def __post_init__(self) -> None:
        where = "manifest.redaction.passes"
        if self.method not in REDACTION_METHODS:
            raise FormatError(f"redaction method {self.method!r} is not one of "
                              f"{', '.join(REDACTION_METHODS)}", requirement="REDACT-2",
                              location=where)
        if not 0.0 <= self.margin <= 1.0:
            raise FormatError(f"redaction margin {self.margin} is not in [0, 1]",
                              requirement="REDACT-2", location=where)
        found = sorted(d.redaction_class for d in self.detectors)
        if found != sorted(self.classes):
            raise FormatError(f"a pass over {list(self.classes)} names detectors for {found}; "
                              "each class needs exactly one", requirement="REDACT-2",
                              location=where)

    def to_dict(self) -> dict[str, Any]:
        return {"classes": list(self.classes), "method": self.method, "margin": self.margin,
                "detectors": [d.to_dict() for d in self.detectors], "time_utc": self.time_utc,
                "tool": self.tool, "tool_version": self.tool_version}

    @classmethod
    def from_dict(cls, data: Any, index: int, strict: bool = True) -> RedactionPass:
        location = f"manifest.redaction.passes[{index}]"
        f = Fields(data, location, "REDACT-2", strict)
        detectors = tuple(RedactionDetector.from_dict(d, f"{location}.detectors[{i}]", strict)
                          for i, d in enumerate(f.list("detectors")))
        entry = cls(classes=_classes(f, "classes", strict), method=f.str("method"),
                    margin=f.float("margin"), detectors=detectors, time_utc=f.str("time_utc"),
                    tool=f.str("tool"), tool_version=f.str("tool_version"))
        f.done()
        return entry


@dataclass(frozen=True, kw_only=True)
class Redaction:
    """The manifest's ``redaction``: every pass applied to the map's images, in order."""

    passes: tuple[RedactionPass, ...]

    def __post_init__(self) -> None:
        if not self.passes:
            raise FormatError("a redaction record needs at least one pass",
                              requirement="REDACT-1", location="manifest.redaction")

    @property
    def classes(self) -> tuple[str, ...]:
        """The classes of every pass, in registry order (unknown ones after)."""
        names = {c for p in self.passes for c in p.classes}
        order = {c: i for i, c in enumerate(REDACTION_CLASSES)}
        return tuple(sorted(names, key=lambda c: (order.get(c, len(order)), c)))

    def merged(self, others: Iterable[Redaction | None]) -> Redaction:
        """This record with the passes of ``others`` it lacks appended (a merged map's)."""
        passes = list(self.passes)
        for other in others:
            passes += [p for p in (other.passes if other else ()) if p not in passes]
        return Redaction(passes=tuple(passes))

    def to_dict(self) -> dict[str, Any]:
        return {"classes": list(self.classes), "passes": [p.to_dict() for p in self.passes]}

    @classmethod
    def from_dict(cls, data: Any, strict: bool = True) -> Redaction:
        f = Fields(data, "manifest.redaction", "REDACT-1", strict)
        classes = _classes(f, "classes", strict)
        record = cls(passes=tuple(RedactionPass.from_dict(p, i, strict)
                                  for i, p in enumerate(f.list("passes"))))
        f.done()
        if set(classes) != set(record.classes):
            raise FormatError(f"classes {list(classes)} are not those of the passes "
                              f"({list(record.classes)})", requirement="REDACT-1",
                              location="manifest.redaction.classes")
        return record


def merge_redactions(records: Iterable[Redaction | None]) -> Redaction | None:
    """One record holding every pass of ``records`` (None when none has one)."""
    present = [r for r in records if r is not None]
    return present[0].merged(present[1:]) if present else None
