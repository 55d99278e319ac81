"""The validator: checks a map file against every requirement of the spec it can test.

:func:`validate` never raises for bad content; it returns a :class:`ValidationReport` whose
findings name the requirement (``POSE-2``), the location (``frames[f0012].q_world_cam``) and
what is wrong. ``report.readable`` is False when the file is not an sfmap container at all.
"""

from __future__ import annotations

import functools
import hashlib
import os
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from ._layout import FRAME_COLUMNS, SIGMA_COLUMNS, StorageReader, array_digest
from ._zip import ReadLimits
from .codecs import (
    ImageSizeError,
    decode_depth_png,
    decode_image,
    decode_sigma_png,
    image_codec,
)
from .errors import FormatError, NewerMinorVersionWarning, NotAnSfmapFileError, SfmapError
from .manifest import Manifest
from .model import DESCRIPTOR_NORM_TOLERANCE, FORMAT_VERSION, ID_PATTERN, TIME_SYSTEMS
from .pose import QUAT_NORM_TOLERANCE
from .reader import FrameTable, open_storage, read_frame_table
from .redaction import NOT_EXAMINED
from .spatial import BLOCKS, CENTRES, INDEX_ARRAYS, ORDER, SpatialIndex

__all__ = ["Finding", "ValidationReport", "validate"]

#: Findings kept per requirement before the rest are summarised in one line.
MAX_FINDINGS_PER_REQUIREMENT = 20
_UNREADABLE = ("CORE-1", "ZIP-1")
#: POSE-4: frames whose positions all lie within this box (metres) share one position.
COLLAPSED_EXTENT_M = 1e-6


@dataclass(frozen=True)
class Finding:
    level: Literal["error", "warning"]
    requirement: str
    location: str
    message: str

    def to_dict(self) -> dict[str, str]:
        return {"level": self.level, "requirement": self.requirement,
                "location": self.location, "message": self.message}

    def __str__(self) -> str:
        return f"{self.level}: {self.requirement} {self.location}: {self.message}"


@dataclass
class ValidationReport:
    path: str
    readable: bool = True
    encoding: str | None = None
    format_version: str | None = None
    frame_count: int | None = None
    #: Per redaction class the frames examined for it (REDACT-3); None: no redaction record.
    redacted_frames: dict[str, int] | None = None
    findings: list[Finding] = field(default_factory=list)
    _counts: Counter[str] = field(default_factory=Counter, repr=False)

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "error"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "warning"]

    @property
    def valid(self) -> bool:
        return self.readable and not self.errors

    @property
    def requirements_broken(self) -> list[str]:
        return sorted({f.requirement for f in self.errors})

    @property
    def exit_code(self) -> int:
        """0 valid, 1 invalid, 2 unreadable or not an sfmap file (the CLI's exit codes)."""
        return 2 if not self.readable else (1 if self.errors else 0)

    def add(self, level: Literal["error", "warning"], requirement: str, location: str,
            message: str) -> None:
        self._counts[requirement] += 1
        if self._counts[requirement] <= MAX_FINDINGS_PER_REQUIREMENT:
            self.findings.append(Finding(level, requirement, location, message))

    def error(self, requirement: str, location: str, message: str) -> None:
        self.add("error", requirement, location, message)

    def warning(self, requirement: str, location: str, message: str) -> None:
        self.add("warning", requirement, location, message)

    def from_exception(self, exc: SfmapError, default_location: str = "") -> None:
        self.error(exc.requirement or "CORE-2", exc.location or default_location,
                   exc.args[0] if exc.args else str(exc))

    def summarise_overflow(self) -> None:
        for requirement, count in sorted(self._counts.items()):
            if count > MAX_FINDINGS_PER_REQUIREMENT:
                extra = count - MAX_FINDINGS_PER_REQUIREMENT
                level = next(f.level for f in self.findings if f.requirement == requirement)
                self.findings.append(Finding(level, requirement, "*",
                                             f"{extra} more findings of {requirement}"))

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "valid": self.valid, "readable": self.readable,
                "encoding": self.encoding, "format_version": self.format_version,
                "frame_count": self.frame_count, "requirements_broken": self.requirements_broken,
                "redacted_frames": self.redacted_frames,
                "findings": [f.to_dict() for f in self.findings]}


def validate(path: str | os.PathLike[str], *, check_blobs: bool = True,
             limits: ReadLimits | None = None,
             progress: Callable[[int, int], None] | None = None) -> ValidationReport:
    """Check ``path`` against the spec; ``check_blobs`` decodes every image and depth grid.

    ``progress(done, total)`` is called while blobs are checked.
    """
    report = ValidationReport(path=str(path))
    try:
        storage = open_storage(Path(path), limits)
    except (NotAnSfmapFileError, FileNotFoundError) as exc:
        report.readable = False
        report.error("CORE-1", "file", exc.args[0] if exc.args else str(exc))
        return report
    except FormatError as exc:
        report.readable = exc.requirement not in _UNREADABLE
        report.from_exception(exc, "file")
        return report
    try:
        report.encoding = storage.encoding
        _validate_storage(storage, report, check_blobs, progress)
    finally:
        storage.close()
    report.summarise_overflow()
    return report


def _validate_storage(storage: StorageReader, report: ValidationReport, check_blobs: bool,
                      progress: Callable[[int, int], None] | None) -> None:
    try:
        payload = storage.manifest_bytes()
    except FormatError as exc:
        report.from_exception(exc, "manifest")
        return
    digest = storage.manifest_digest()
    if digest is None:
        report.error("INT-1", "manifest", "no stored manifest checksum")
    elif hashlib.sha256(payload).hexdigest() != digest:
        report.error("INT-1", "manifest", "manifest checksum does not match its content")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", NewerMinorVersionWarning)
        try:
            manifest = Manifest.from_json(payload, check_extensions=False)
        except FormatError as exc:
            report.from_exception(exc, "manifest")
            return
    for warning in caught:
        if issubclass(warning.category, NewerMinorVersionWarning):
            report.warning("VER-2", "manifest.format_version", str(warning.message))
    report.format_version = manifest.version_string
    report.frame_count = manifest.frame_count
    try:
        manifest.check_extensions()
    except FormatError as exc:
        report.from_exception(exc)
    try:
        frames = read_frame_table(storage, manifest)
    except FormatError as exc:
        report.from_exception(exc)
        return
    _check_arrays(storage, manifest, frames, report)
    _check_frames(manifest, frames, report)
    _check_spatial_index(storage, manifest, frames, report)
    _check_descriptors(storage, manifest, report)
    if check_blobs:
        _check_blobs(storage, manifest, frames, report, progress)


def _expected_arrays(manifest: Manifest) -> set[str]:
    paths = {f"frames/{c.name}" for c in FRAME_COLUMNS}
    paths |= {f"frames/scores/{s}" for s in manifest.score_names}
    if manifest.redaction is not None:
        paths |= {f"frames/redaction/{c}" for c in manifest.redaction.classes}
    if manifest.has_pose_covariance:
        paths.add("frames/pose_covariance")
    if manifest.has_depth_sigma:
        paths |= {f"frames/{c.name}" for c in SIGMA_COLUMNS}
    if manifest.spatial_index is not None:
        paths |= set(INDEX_ARRAYS)
    for info in manifest.descriptor_sets:
        paths.add(f"descriptors/{info.name}/matrix")
        paths |= {f"descriptors/{info.name}/params/{p}" for p in info.params}
    for ext in manifest.extensions:
        paths |= {f"extensions/{ext.name}/{a}" for a in ext.arrays}
    return paths


def _check_arrays(storage: StorageReader, manifest: Manifest, frames: FrameTable,
                  report: ValidationReport) -> None:
    """Unknown and missing arrays (CORE-4, CORE-3, DESC-4, EXT-3) and their digests (INT-2);
    frame columns already loaded are hashed from memory, not read again."""
    loaded = frames.arrays()
    expected = _expected_arrays(manifest)
    present = set(storage.array_paths())
    strict = manifest.format_version[1] <= FORMAT_VERSION[1]
    for path in sorted(present - expected):
        if strict:
            report.error("CORE-4", path, "array is not described by the manifest")
    for path in sorted(expected - present):
        requirement = "EXT-3" if path.startswith("extensions/") else (
            "DESC-4" if "/params/" in path else "CORE-3")
        report.error(requirement, path, "array described by the manifest is missing")
    for path in sorted(present & expected):
        stored = manifest.integrity.get(path)
        if stored is None:
            report.error("INT-2", path, "array has no checksum in manifest.integrity")
            continue
        try:
            if path in loaded:
                actual = array_digest(loaded[path])
            elif path.endswith("/matrix"):
                actual = _lazy_digest(storage, path)
            else:
                actual = array_digest(storage.read_array(path))
        except FormatError as exc:
            report.from_exception(exc, path)
            continue
        if actual != stored:
            report.error("INT-2", path, "array checksum does not match its content")
    for path in sorted(set(manifest.integrity) - present - expected):
        report.error("INT-2", path, "checksum listed for an array that is not in the file")


def _lazy_digest(storage: StorageReader, path: str) -> str:
    matrix = storage.lazy_array(path)
    if len(matrix.shape) != 2 or np.dtype(matrix.dtype).kind not in "fiu":
        return array_digest(storage.read_array(path))  # not a matrix: DESC-2 says so
    digest = hashlib.sha256()
    for start in range(0, matrix.shape[0], 4096):
        block = np.asarray(matrix[start:start + 4096])
        digest.update(np.ascontiguousarray(block, dtype=block.dtype.newbyteorder("<")).tobytes())
    return digest.hexdigest()


def _check_frames(manifest: Manifest, frames: FrameTable, report: ValidationReport) -> None:
    ids = [str(i) for i in frames.frame_id]
    seen: set[str] = set()
    for frame_id in ids:
        if not ID_PATTERN.match(frame_id):
            report.error("CORE-5", f"frames[{frame_id}].frame_id",
                         f"frame id does not match {ID_PATTERN.pattern}")
        if frame_id in seen:
            report.error("CORE-5", f"frames[{frame_id}].frame_id", "duplicate frame id")
        seen.add(frame_id)

    cameras = {c.camera_id: c for c in manifest.cameras}
    sessions = {s.session_id for s in manifest.sessions}
    for column, known, what in ((frames.session_id, sessions, "session"),
                                (frames.camera_id, set(cameras), "camera")):
        for i in np.flatnonzero(~np.isin(column, list(known))):
            report.error("CORE-6", f"frames[{ids[i]}].{what}_id",
                         f"{what} {column[i]!r} is not declared in the manifest")
    for i in np.flatnonzero(~np.isin(frames.time_system, TIME_SYSTEMS)):
        report.error("TIME-1", f"frames[{ids[i]}].time_system",
                     f"time system {frames.time_system[i]!r} is not one of "
                     f"{', '.join(TIME_SYSTEMS)}")

    finite = np.isfinite(frames.t_world_cam).all(axis=1) & np.isfinite(frames.q_world_cam).all(1)
    for i in np.flatnonzero(~finite):
        report.error("POSE-1", f"frames[{ids[i]}].t_world_cam", "pose contains NaN or infinity")
    norms = np.linalg.norm(frames.q_world_cam, axis=1)
    for i in np.flatnonzero(finite & (np.abs(norms - 1.0) > QUAT_NORM_TOLERANCE)):
        report.error("POSE-2", f"frames[{ids[i]}].q_world_cam",
                     f"quaternion norm is {norms[i]:.9f}, expected 1")
    if frames.pose_covariance is not None:
        _check_covariance(frames.pose_covariance, ids, report)
    centres = frames.t_world_cam[finite]
    if len(centres) >= 2 and np.ptp(centres, axis=0).max() <= COLLAPSED_EXTENT_M:
        report.warning("POSE-4", "frames.t_world_cam",
                       f"all {len(centres)} frames share one position "
                       f"({', '.join(f'{v:.3f}' for v in centres[0])}): a degenerate "
                       "geo-referencing or import collapsed the trajectory")

    quality = frames.image_quality
    for i in np.flatnonzero(~((quality == -1) | ((quality >= 1) & (quality <= 100)))):
        report.error("IMG-3", f"frames[{ids[i]}].image_quality",
                     f"image quality {quality[i]} is neither -1 (unknown) nor 1..100")

    has_depth = frames.depth_nbytes > 0
    named = frames.depth_camera_id != ""
    for i in np.flatnonzero(has_depth != named):
        report.error("DEPTH-3", f"frames[{ids[i]}].depth_camera_id",
                     "depth_camera_id must be set exactly when the frame has a depth blob")
    unit = frames.depth_unit_m
    for i in np.flatnonzero(has_depth & ~(np.isfinite(unit) & (unit > 0))):
        report.error("DEPTH-3", f"frames[{ids[i]}].depth_unit_m",
                     f"depth unit {unit[i]} must be a positive number of metres")
    for i in np.flatnonzero(named & ~np.isin(frames.depth_camera_id, list(cameras))):
        report.error("CORE-6", f"frames[{ids[i]}].depth_camera_id",
                     f"camera {frames.depth_camera_id[i]!r} is not declared in the manifest")
    for camera_id in sorted(set(frames.depth_camera_id[named]) & set(cameras)):
        if cameras[camera_id].model not in ("PINHOLE", "SIMPLE_PINHOLE"):
            report.error("DEPTH-4", f"cameras[{camera_id}].model",
                         f"depth grids need a pinhole camera, not {cameras[camera_id].model}")
    for i in np.flatnonzero(frames.has_depth_sigma & ~has_depth):
        report.error("DEPTH-5", f"frames[{ids[i]}].depth_sigma",
                     "a depth sigma needs a depth blob")

    _check_scores(frames, ids, report)
    _check_redaction(frames, ids, report)
    used = set(frames.session_id.tolist())
    for session in manifest.sessions:
        if session.session_id not in used:
            report.warning("SESS-3", f"sessions[{session.session_id}]", "session has no frames")


def _check_spatial_index(storage: StorageReader, manifest: Manifest, frames: FrameTable,
                         report: ValidationReport) -> None:
    """INDEX-1..3: the index's arrays have their shapes, its order is a permutation whose
    centres are the frames' positions, and each block's box holds its entries."""
    info = manifest.spatial_index
    if info is None:
        if manifest.format_version >= (1, 3) and len(frames):
            report.warning("INDEX-1", "manifest.spatial_index", "the map has no spatial "
                           "index: queries read the whole frame table (sfmap convert adds one)")
        return
    count = len(frames)
    expected = {ORDER: ("int64", (count,)), CENTRES: ("float64", (count, 3)),
                BLOCKS: ("float64", (info.block_count(count), 6))}
    arrays = {}
    for path, (dtype, shape) in expected.items():
        try:
            array = storage.read_array(path)
        except FormatError:
            return  # missing: reported by _check_arrays
        if array.dtype != np.dtype(dtype) or array.shape != shape:
            report.error("INDEX-1", path, f"expected {dtype} {shape}, found {array.dtype} "
                                          f"{array.shape}")
            return
        arrays[path] = array
    order, centres, blocks = arrays[ORDER], arrays[CENTRES], arrays[BLOCKS]
    if not np.array_equal(np.sort(order), np.arange(count)):
        report.error("INDEX-2", ORDER, "is not a permutation of the frame indices")
        return
    positions = frames.t_world_cam[order]
    wrong = np.flatnonzero(~np.all(centres == positions, axis=1)
                           & np.isfinite(positions).all(axis=1))  # NaN poses: POSE-1
    for k in wrong:
        report.error("INDEX-2", f"{CENTRES}[{k}]", f"is not the position of frame "
                     f"{frames.frame_id[order[k]]} (the index must be rebuilt: sfmap convert)")
    block = np.arange(count) // info.block_size
    # written as "not inside" so that a NaN bound contains nothing
    outside = np.flatnonzero(~(np.all(centres >= blocks[block, :3], axis=1)
                               & np.all(centres <= blocks[block, 3:], axis=1)))
    for k in outside:
        report.error("INDEX-3", f"{BLOCKS}[{block[k]}]", f"does not contain entry {k} (frame "
                     f"{frames.frame_id[order[k]]})")
    if wrong.size or outside.size:
        return
    try:  # what the reader accepts is what the validator accepts (e.g. the arrays' layout)
        SpatialIndex(storage, info, count)
    except FormatError as exc:
        report.from_exception(exc, BLOCKS)


def _check_covariance(covariance: np.ndarray, ids: list[str], report: ValidationReport) -> None:
    present = ~np.isnan(covariance).all(axis=(1, 2))
    for i in np.flatnonzero(present):
        cov = covariance[i]
        if not np.isfinite(cov).all() or not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12):
            report.error("POSE-3", f"frames[{ids[i]}].pose_covariance",
                         "covariance must be finite and symmetric")
        elif np.linalg.eigvalsh(cov).min() < -1e-9 * max(1.0, float(np.abs(cov).max())):
            report.error("POSE-3", f"frames[{ids[i]}].pose_covariance",
                         "covariance is not positive semi-definite")


def _check_scores(frames: FrameTable, ids: list[str], report: ValidationReport) -> None:
    for name, values in frames.scores.items():
        for i in np.flatnonzero(np.isinf(values)):
            report.error("SCORE-1", f"frames[{ids[i]}].scores.{name}",
                         "score is infinite (use NaN for unknown)")
        if name == "dynamic_ratio":
            bad = np.isfinite(values) & ((values < 0) | (values > 1))
            for i in np.flatnonzero(bad):
                report.error("SCORE-2", f"frames[{ids[i]}].scores.dynamic_ratio",
                             f"dynamic_ratio {values[i]} outside 0..1")
        if name == "uncertainty":
            for i in np.flatnonzero(np.isfinite(values) & (values < 0)):
                report.error("SCORE-2", f"frames[{ids[i]}].scores.uncertainty",
                             f"uncertainty {values[i]} is negative")


def _check_redaction(frames: FrameTable, ids: list[str], report: ValidationReport) -> None:
    """REDACT-3: counts are -1 (not examined) or a number of regions; a map that declares
    redaction but has frames never examined gets a warning naming how many."""
    if frames.redaction:
        report.redacted_frames = {name: int((counts >= 0).sum())
                                  for name, counts in frames.redaction.items()}
    for name, counts in frames.redaction.items():
        for i in np.flatnonzero(counts < NOT_EXAMINED):
            report.error("REDACT-3", f"frames[{ids[i]}].redaction.{name}",
                         f"count {counts[i]} is below -1")
        missed = np.flatnonzero(counts == NOT_EXAMINED)
        if missed.size:
            report.warning("REDACT-3", f"frames[{ids[missed[0]]}].redaction.{name}",
                           f"{missed.size} of {len(counts)} images were not examined for "
                           f"{name} (redact the map again to cover them)")


def _check_descriptors(storage: StorageReader, manifest: Manifest,
                       report: ValidationReport) -> None:
    for info in manifest.descriptor_sets:
        path = f"descriptors/{info.name}/matrix"
        try:
            matrix = storage.lazy_array(path)
        except FormatError as exc:
            report.from_exception(exc, path)
            continue
        expected = (manifest.frame_count, info.card.dim)
        if tuple(matrix.shape) != expected:
            report.error("DESC-2", path, f"matrix is {tuple(matrix.shape)}, expected {expected} "
                         "(frame_count x dim)")
            continue
        if np.dtype(matrix.dtype) != np.dtype(info.dtype):
            report.error("DESC-2", path, f"matrix dtype {matrix.dtype}, manifest says {info.dtype}")
            continue
        for start in range(0, matrix.shape[0], 4096):
            block = np.asarray(matrix[start:start + 4096], dtype=np.float64)
            bad_rows = ~np.isfinite(block).all(axis=1)
            if info.card.normalization == "l2":
                norms = np.linalg.norm(block, axis=1)
                bad_rows |= np.abs(norms - 1.0) > DESCRIPTOR_NORM_TOLERANCE
            for row in np.flatnonzero(bad_rows):
                report.error("DESC-5", f"{path}[{start + row}]",
                             "row is not finite and L2-normalised as the model card says")


def _check_blobs(storage: StorageReader, manifest: Manifest, frames: FrameTable,
                 report: ValidationReport, progress: Callable[[int, int], None] | None) -> None:
    cameras = {c.camera_id: c for c in manifest.cameras}
    total = len(frames)
    used: set[str] = set()
    for i in range(total):
        frame_id = str(frames.frame_id[i])
        image = _read_checked(storage, "image", i, frame_id, frames, report)
        if image is not None:
            problem = manifest.undeclared_codec(image)
            if problem:
                report.error("IMG-4", f"frames[{frame_id}].image", problem)
            codec = image_codec(image)
            if codec is not None:
                used.add(codec)
            _check_decoded(image, "image", cameras.get(str(frames.camera_id[i])),
                           f"frames[{frame_id}].image", report)
        if frames.depth_nbytes[i] > 0:
            depth = _read_checked(storage, "depth", i, frame_id, frames, report)
            grid = None if depth is None else _check_decoded(
                depth, "depth", cameras.get(str(frames.depth_camera_id[i])),
                f"frames[{frame_id}].depth", report)
            if frames.has_depth_sigma[i]:
                _check_sigma(storage, i, frame_id, frames, grid, report)
        if progress is not None and (i % 256 == 255 or i == total - 1):
            progress(i + 1, total)
    unused = [c for c in manifest.image_codecs if c not in used]
    if unused and manifest.format_version >= (1, 4):
        report.error("IMG-4", "manifest.image_codecs", f"declares {', '.join(unused)}, which no "
                     "frame's image uses")


def _check_sigma(storage: StorageReader, index: int, frame_id: str, frames: FrameTable,
                 grid: NDArray[np.uint16] | None, report: ValidationReport) -> None:
    """A depth-sigma blob: checksum, 8-bit PNG of the depth grid's size, and values only
    on valid depth cells (DEPTH-5)."""
    location = f"frames[{frame_id}].depth_sigma"
    data = _read_checked(storage, "depth_sigma", index, frame_id, frames, report)
    if data is None:
        return
    try:
        sigma = decode_sigma_png(data)
    except Exception as exc:  # noqa: BLE001 - any decoder failure breaks the requirement
        report.error("DEPTH-5", location, f"depth sigma is not an 8-bit greyscale PNG: {exc}")
        return
    if grid is None:
        return
    if sigma.shape != grid.shape:
        report.error("DEPTH-5", location, f"depth sigma is {sigma.shape[1]}x{sigma.shape[0]}, "
                     f"its depth grid {grid.shape[1]}x{grid.shape[0]}")
    elif np.any((sigma > 0) & (grid == 0)):
        report.error("DEPTH-5", location, f"{int(np.sum((sigma > 0) & (grid == 0)))} cells "
                     "have a sigma but no valid depth")


def _read_checked(storage: StorageReader, kind: Literal["image", "depth", "depth_sigma"],
                  index: int,
                  frame_id: str, frames: FrameTable, report: ValidationReport) -> bytes | None:
    """A blob, after checking its size and checksum against the table (INT-3)."""
    location = f"frames[{frame_id}].{kind}"
    try:
        data = storage.read_blob(kind, index, frame_id)
    except FormatError as exc:
        report.from_exception(exc, location)
        return None
    _check_blob(data, getattr(frames, f"{kind}_nbytes")[index],
                getattr(frames, f"{kind}_sha256")[index], location, report)
    return data


def _check_blob(data: bytes, nbytes: int, sha256: np.ndarray, location: str,
                report: ValidationReport) -> None:
    if len(data) != nbytes:
        report.error("INT-3", location, f"blob has {len(data)} bytes, the table says {nbytes}")
    elif hashlib.sha256(data).digest() != sha256.tobytes():
        report.error("INT-3", location, "blob checksum does not match its content")


def _check_decoded(data: bytes, kind: Literal["image", "depth"], camera: Any, location: str,
                   report: ValidationReport) -> Any:
    """Decode a blob (IMG-1 / DEPTH-1) and compare its size with its camera (IMG-2 /
    DEPTH-2); returns the decoded pixels, or None when they cannot be decoded."""
    decode, what, decode_req, size_req = (
        (decode_image, "a readable JPEG, WebP or AVIF image", "IMG-1", "IMG-2") if kind == "image"
        else (decode_depth_png, "a 16-bit greyscale PNG", "DEPTH-1", "DEPTH-2"))
    if kind == "image" and camera is not None:  # the size is checked before decoding
        decode = functools.partial(decode_image, size=(camera.width, camera.height))
    try:
        pixels = decode(data)
    except ImageSizeError as exc:
        report.error(size_req, location, f"{exc} (camera {camera.camera_id})")
        return None
    except Exception as exc:  # noqa: BLE001 - any decoder failure breaks the decode requirement
        report.error(decode_req, location, f"{kind} is not {what}: {exc}")
        return None
    if camera is not None and pixels.shape[:2] != (camera.height, camera.width):
        report.error(size_req, location, f"{kind} is {pixels.shape[1]}x{pixels.shape[0]}, "
                     f"camera {camera.camera_id} is {camera.width}x{camera.height}")
    return pixels
