"""The map manifest: identity, datum, cameras, sessions, descriptor sets, history, integrity.

The manifest is one JSON object stored verbatim by both encodings. Parsing reads
``format_version`` before anything else (spec VER): an unknown major version is refused, a newer
minor is read with a :class:`~sfmap_format.errors.NewerMinorVersionWarning` and its unknown
fields are ignored.
"""

from __future__ import annotations

import json
import re
import warnings
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from ._json import Fields, brief
from .codecs import IMAGE_CODECS, image_codec
from .errors import (
    FormatError,
    NewerMinorVersionWarning,
    UnsupportedExtensionError,
    UnsupportedVersionError,
)
from .model import (
    FORMAT_NAME,
    FORMAT_VERSION,
    SCORE_NAME_PATTERN,
    Camera,
    Datum,
    DescriptorSetInfo,
    Extension,
    ProvenanceEntry,
    Session,
)
from .redaction import Redaction
from .spatial import SpatialIndexInfo

__all__ = ["KNOWN_EXTENSIONS", "Manifest", "parse_version"]

#: Extensions this library implements; an unknown one with ``must_understand`` is refused.
KNOWN_EXTENSIONS: frozenset[str] = frozenset()
_VERSION = re.compile(r"\A([0-9]+)\.([0-9]+)\Z", re.ASCII)
_UUID = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")


def parse_version(value: Any) -> tuple[int, int]:
    match = _VERSION.match(value) if isinstance(value, str) else None
    if not match:
        raise FormatError(f"format_version {value!r} is not 'major.minor'", requirement="VER-3",
                          location="manifest.format_version")
    return int(match.group(1)), int(match.group(2))


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON (strict JSON has no NaN or Infinity)")


@dataclass(frozen=True, kw_only=True)
class Manifest:
    """Everything about a map except its per-frame columns, blobs and arrays."""

    map_id: str
    created_utc: str
    writer_name: str
    writer_version: str
    datum: Datum
    frame_count: int
    format_version: tuple[int, int] = FORMAT_VERSION
    cameras: tuple[Camera, ...] = ()
    sessions: tuple[Session, ...] = ()
    descriptor_sets: tuple[DescriptorSetInfo, ...] = ()
    provenance: tuple[ProvenanceEntry, ...] = ()
    extensions: tuple[Extension, ...] = ()
    score_names: tuple[str, ...] = ()
    has_pose_covariance: bool = False
    #: Whether the frame table has the depth-sigma columns (DEPTH-5, since 1.2).
    has_depth_sigma: bool = False
    #: The stored spatial index's parameters (INDEX-1, since 1.3); None without one.
    spatial_index: SpatialIndexInfo | None = None
    #: The image codecs the frames use, in registry order (IMG-4, since 1.4); maps of older
    #: versions hold JPEG only.
    image_codecs: tuple[str, ...] = ("jpeg",)
    #: What was redacted in the images (REDACT, since 1.5); None: nothing.
    redaction: Redaction | None = None
    integrity: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not _UUID.match(self.map_id):
            raise FormatError(f"map_id {brief(self.map_id)} is not a lowercase UUID",
                              requirement="CORE-2", location="manifest.map_id")
        for what, ids, requirement in (
                ("camera id", [c.camera_id for c in self.cameras], "CAM-4"),
                ("session id", [s.session_id for s in self.sessions], "SESS-1"),
                ("descriptor set", [d.name for d in self.descriptor_sets], "DESC-1"),
                ("extension", [e.name for e in self.extensions], "EXT-1"),
                ("score name", list(self.score_names), "SCORE-1")):
            duplicates = sorted(str(i) for i, n in Counter(ids).items() if n > 1)
            if duplicates:
                raise FormatError(f"duplicate {what}: {brief(duplicates)}",
                                  requirement=requirement, location="manifest")
        for name in self.score_names:
            if not SCORE_NAME_PATTERN.match(name):
                raise FormatError(f"score name {brief(name)} does not match "
                                  f"{SCORE_NAME_PATTERN.pattern}", requirement="SCORE-1",
                                  location="manifest.score_names")

    @property
    def version_string(self) -> str:
        return f"{self.format_version[0]}.{self.format_version[1]}"

    def camera(self, camera_id: str) -> Camera:
        for camera in self.cameras:
            if camera.camera_id == camera_id:
                return camera
        raise KeyError(camera_id)

    def to_dict(self) -> dict[str, Any]:
        optional: dict[str, Any] = {"has_depth_sigma": True} if self.has_depth_sigma else {}
        if self.spatial_index is not None:
            optional["spatial_index"] = self.spatial_index.to_dict()
        if self.redaction is not None:
            optional["redaction"] = self.redaction.to_dict()
        return {**optional,
            "format": FORMAT_NAME,
            "format_version": self.version_string,
            "map_id": self.map_id,
            "created_utc": self.created_utc,
            "writer": {"name": self.writer_name, "version": self.writer_version},
            "datum": self.datum.to_dict(),
            "cameras": [c.to_dict() for c in self.cameras],
            "sessions": [s.to_dict() for s in self.sessions],
            "descriptor_sets": [d.to_dict() for d in self.descriptor_sets],
            "image_codecs": list(self.image_codecs),
            "provenance": [p.to_dict() for p in self.provenance],
            "extensions": [e.to_dict() for e in self.extensions],
            "frame_count": self.frame_count,
            "score_names": list(self.score_names),
            "has_pose_covariance": self.has_pose_covariance,
            "integrity": {"algorithm": "sha256", "arrays": dict(sorted(self.integrity.items()))},
        }

    @classmethod
    def from_json(cls, data: bytes, check_extensions: bool = True) -> Manifest:
        """Parse manifest bytes; raises FormatError subclasses naming the requirement broken."""
        try:
            raw = json.loads(data.decode("utf-8"), parse_constant=_no_constant)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
            raise FormatError(f"manifest is not valid UTF-8 JSON: {reason}",
                              requirement="CORE-2", location="manifest") from None
        if not isinstance(raw, dict):
            raise FormatError("manifest is not a JSON object", requirement="CORE-2",
                              location="manifest")
        if raw.get("format") != FORMAT_NAME:
            raise FormatError(f"format is {raw.get('format')!r}, expected 'sfmap'",
                              requirement="CORE-2", location="manifest.format")
        version = parse_version(raw.get("format_version"))
        if version[0] != FORMAT_VERSION[0]:
            raise UnsupportedVersionError(
                f"format version {version[0]}.{version[1]} has major {version[0]}; this library "
                f"reads major {FORMAT_VERSION[0]} only (upgrade sfmap to read this file)",
                requirement="VER-1", location="manifest.format_version")
        strict = version[1] <= FORMAT_VERSION[1]
        if not strict:
            warnings.warn(f"format version {version[0]}.{version[1]} is newer than "
                          f"{FORMAT_VERSION[0]}.{FORMAT_VERSION[1]}; fields this library does "
                          "not know are ignored", NewerMinorVersionWarning, stacklevel=3)
        f = Fields(raw, "manifest", "CORE-2", strict)
        f.str("format")
        f.str("format_version")
        writer = Fields(f.object("writer"), "manifest.writer", "CORE-2", strict)
        integrity = Fields(f.object("integrity"), "manifest.integrity", "INT-2", strict)
        integrity.str("algorithm", choices=("sha256",))
        arrays = integrity.object("arrays")
        if not all(isinstance(v, str) for v in arrays.values()):
            raise integrity.error("arrays", "digests must be hex strings")
        integrity.done()
        extensions = tuple(Extension.from_dict(e, i, strict)
                           for i, e in enumerate(f.list("extensions")))
        manifest = cls(
            format_version=version,
            map_id=f.str("map_id"),
            created_utc=f.str("created_utc"),
            writer_name=writer.str("name"),
            writer_version=writer.str("version"),
            datum=Datum.from_dict(f.object("datum"), strict),
            cameras=tuple(Camera.from_dict(c, i, strict) for i, c in enumerate(f.list("cameras"))),
            sessions=tuple(Session.from_dict(s, i, strict)
                           for i, s in enumerate(f.list("sessions"))),
            descriptor_sets=tuple(DescriptorSetInfo.from_dict(d, i, strict)
                                  for i, d in enumerate(f.list("descriptor_sets"))),
            provenance=tuple(ProvenanceEntry.from_dict(p, i, strict)
                             for i, p in enumerate(f.list("provenance"))),
            extensions=extensions,
            frame_count=f.int("frame_count", minimum=0),
            score_names=tuple(f.str_list("score_names")),
            has_pose_covariance=f.bool("has_pose_covariance", False),
            has_depth_sigma=f.bool("has_depth_sigma", False),
            spatial_index=(SpatialIndexInfo.from_dict(f.object("spatial_index"), strict)
                           if "spatial_index" in raw else None),
            image_codecs=_image_codecs(f, version, strict),
            redaction=_redaction(f, version, strict),
            integrity=arrays,
        )
        writer.done()
        f.done()
        if check_extensions:
            manifest.check_extensions()
        return manifest

    def undeclared_codec(self, image: bytes) -> str | None:
        """Why ``image`` breaks IMG-4 (its codec is not among ``image_codecs``), or None."""
        codec = image_codec(image)
        if codec is None or codec in self.image_codecs:
            return None
        return (f"image is {codec.upper()}, which the manifest's image_codecs "
                f"({', '.join(self.image_codecs) or 'none'}) does not declare")

    @property
    def decodable_image_codecs(self) -> tuple[str, ...]:
        """The declared codecs this library decodes (a newer minor may name others)."""
        return tuple(c for c in self.image_codecs if c in IMAGE_CODECS)

    def check_extensions(self) -> None:
        """Refuse unknown extensions that are marked must_understand (spec EXT-2)."""
        for ext in self.extensions:
            if ext.must_understand and ext.name not in KNOWN_EXTENSIONS:
                raise UnsupportedExtensionError(
                    f"extension {ext.name!r} (version {ext.version}) is marked must_understand "
                    "and this library does not implement it", requirement="EXT-2",
                    location=f"extensions[{ext.name}]")


def _redaction(f: Fields, version: tuple[int, int], strict: bool) -> Redaction | None:
    """``redaction`` (REDACT-1, since 1.5), refused in maps of an older version."""
    if "redaction" not in f.data:
        return None
    if version < (1, 5):
        raise f.error("redaction", f"the field is new in 1.5; a {version[0]}.{version[1]} map "
                      "records no redaction", "REDACT-1")
    return Redaction.from_dict(f.object("redaction"), strict)


def _image_codecs(f: Fields, version: tuple[int, int], strict: bool) -> tuple[str, ...]:
    """``image_codecs`` (IMG-4): JPEG when absent (versions before 1.4, which have no such
    field); distinct names in registry order; names outside the registry are refused,
    except in a newer minor version, which may add codecs (after the known ones)."""
    if "image_codecs" not in f.data:
        return ("jpeg",)
    if version < (1, 4):
        raise f.error("image_codecs", f"the field is new in 1.4; a {version[0]}.{version[1]} "
                      "map holds JPEG images only", "IMG-4")
    names = f.str_list("image_codecs", unique=True)
    unknown = [n for n in names if n not in IMAGE_CODECS]
    if unknown and strict:
        raise f.error("image_codecs", f"unknown image codec(s) {brief(unknown)}; this version "
                      f"knows {', '.join(IMAGE_CODECS)}", "IMG-4")
    registry = list(IMAGE_CODECS)
    known = [n for n in names if n in IMAGE_CODECS]
    if known != sorted(known, key=registry.index) or names[:len(known)] != known:
        raise f.error("image_codecs", f"{brief(names)} is not in registry order "
                      f"({', '.join(registry)})", "IMG-4")
    return tuple(names)
