"""Streaming, atomic map writer.

Frames are added one at a time; their blobs go straight to a temporary file beside the target
and only metadata columns stay in memory. :meth:`MapWriter.close` completes the temporary file
and renames it over the target in one step, so a crash, a kill or Ctrl-C never leaves a partial
file under the target name and never touches an existing target before the new map is complete.
"""

from __future__ import annotations

import glob
import hashlib
import os
import secrets
import uuid
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Self, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._hdf5 import Hdf5Writer, remember_written
from ._json import canonical_json, sha256_hex
from ._layout import FRAME_COLUMNS, SHA256_LEN, SIGMA_COLUMNS, StorageWriter, array_digest
from ._version import __version__
from ._zip import ZipWriter
from .codecs import IMAGE_CODECS, image_codec, image_size, png_header
from .errors import FormatError, TargetExistsError
from .manifest import Manifest
from .model import (
    DESCRIPTOR_NORM_TOLERANCE,
    FORMAT_VERSION,
    Camera,
    Datum,
    DescriptorSetInfo,
    Extension,
    Frame,
    ProvenanceEntry,
    Session,
)
from .redaction import NOT_EXAMINED, Redaction
from .spatial import DEFAULT_BLOCK_SIZE, SpatialIndexInfo, build_spatial_index

__all__ = ["MapWriter", "encoding_for_path", "now_utc", "replace_atomically",
           "write_atomically"]

_PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


def now_utc() -> str:
    """Current time as ISO 8601 UTC with a ``Z`` suffix (the form used in manifests)."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def encoding_for_path(path: Path) -> str:
    """``"hdf5"`` for ``.h5``/``.hdf5`` names, ``"zip"`` for ``.zip``; else a ValueError."""
    suffix = path.suffix.lower()
    if suffix in (".h5", ".hdf5"):
        return "hdf5"
    if suffix == ".zip":
        return "zip"
    raise ValueError(f"{path}: cannot tell the encoding from the name; use .sfmap.h5 or "
                     ".sfmap.zip, or pass encoding=")


def replace_atomically(temporary: Path, target: Path, overwrite: bool) -> None:
    """fsync ``temporary`` and rename it to ``target`` (refusing an existing one unless asked)."""
    with open(temporary, "rb") as handle:
        os.fsync(handle.fileno())
    if overwrite:
        os.replace(temporary, target)
    else:
        try:
            os.link(temporary, target)  # fails if target exists: no race with another writer
        except FileExistsError:
            temporary.unlink(missing_ok=True)
            raise TargetExistsError("output exists; pass overwrite to replace it",
                                    path=str(target)) from None
        except OSError:  # file system without hard links
            if target.exists():
                temporary.unlink(missing_ok=True)
                raise TargetExistsError("output exists; pass overwrite to replace it",
                                        path=str(target)) from None
            os.replace(temporary, target)
        else:
            temporary.unlink()
    try:
        directory = os.open(target.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(directory)
    except OSError:
        pass
    finally:
        os.close(directory)


def temporary_path(target: Path) -> Path:
    """A fresh hidden temporary beside ``target`` (``.NAME.tmp-PID-RANDOM``), after removing
    the temporaries that killed writers of the same target left (their PID is not running)."""
    for stale in target.parent.glob(f".{glob.escape(target.name)}.tmp-*"):
        if is_stale_temporary(stale):
            stale.unlink(missing_ok=True)
    return target.with_name(f".{target.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def is_stale_temporary(path: Path) -> bool:
    """Whether ``path`` is a writer's temporary (``.NAME.tmp-PID-RANDOM``) whose process no
    longer runs: what a killed writer left behind."""
    if not path.name.startswith(".") or ".tmp-" not in path.name:
        return False
    pid = path.name.rsplit(".tmp-", 1)[1].split("-", 1)[0]
    return pid.isdigit() and int(pid) != os.getpid() and not _running(int(pid))


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: existence check only
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: running
    return True


def make_parent(path: Path) -> None:
    """Create the output's folder (and its parents) when missing, as ``mkdir -p`` does."""
    if path.parent.exists() and not path.parent.is_dir():
        raise NotADirectoryError(f"{path.parent}: not a folder, cannot hold {path.name}")
    path.parent.mkdir(parents=True, exist_ok=True)


def write_atomically(path: str | os.PathLike[str], data: bytes, overwrite: bool = False) -> Path:
    """Write ``data`` to a temporary file beside ``path`` and rename it into place."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise TargetExistsError("output exists; pass overwrite to replace it", path=str(path))
    make_parent(path)
    temporary = temporary_path(path)
    try:
        temporary.write_bytes(data)
        replace_atomically(temporary, path, overwrite)
    finally:
        temporary.unlink(missing_ok=True)
    return path


class _Column:
    """A growable typed column (amortised doubling) so millions of rows stay compact."""

    def __init__(self, dtype: str, row_shape: tuple[int, ...], fill: Any = 0) -> None:
        self.dtype, self.row_shape, self.fill = dtype, row_shape, fill
        self.values: list[str] | NDArray[np.generic] = (
            [] if dtype == "str" else np.full((1024,) + row_shape, fill, dtype=dtype))

    def set(self, index: int, value: Any) -> None:
        if isinstance(self.values, list):
            self.values.append(value)
            return
        if index >= self.values.shape[0]:
            grown = np.full((self.values.shape[0] * 2,) + self.row_shape, self.fill,
                            dtype=self.dtype)
            grown[: self.values.shape[0]] = self.values
            self.values = grown
        self.values[index] = value

    def array(self, count: int) -> NDArray[Any]:
        if isinstance(self.values, list):
            return np.asarray(self.values, dtype=str).reshape(count)
        return self.values[:count].copy()


class MapWriter:
    """Write a map file frame by frame.

    Example::

        with MapWriter("out.sfmap.h5", datum=datum, cameras=[cam], sessions=[sess]) as writer:
            writer.add_descriptor_set(info, params={"codebook": centers})
            for frame, jpeg, png, desc in frames:
                writer.add_frame(frame, image=jpeg, depth=png, descriptors={"vlad": desc})

    Descriptor sets and extensions must be declared before the first frame. ``score_names``
    and ``pose_covariance`` create those columns even if no frame fills them (NaN rows). Leaving the
    ``with`` block by an exception discards the temporary file and leaves the target as it was.
    """

    def __init__(self, path: str | os.PathLike[str], *, datum: Datum,
                 cameras: Iterable[Camera], sessions: Iterable[Session],
                 map_id: str | None = None, encoding: str | None = None,
                 overwrite: bool = False, provenance: Iterable[ProvenanceEntry] = (),
                 created_utc: str | None = None, check_blobs: bool = True,
                 score_names: Iterable[str] = (), pose_covariance: bool = False,
                 redaction: Redaction | None = None) -> None:
        self.path = Path(path)
        self.encoding = encoding or encoding_for_path(self.path)
        if self.encoding not in ("hdf5", "zip"):
            raise ValueError(f"unknown encoding {self.encoding!r}; use 'hdf5' or 'zip'")
        if self.path.exists() and not overwrite:
            raise TargetExistsError("output exists; pass overwrite to replace it",
                                    path=str(self.path))
        make_parent(self.path)
        self.overwrite = overwrite
        self.check_blobs = check_blobs
        self.datum = datum
        self.cameras = {c.camera_id: c for c in cameras}
        self.sessions = {s.session_id: s for s in sessions}
        self.map_id = map_id or str(uuid.uuid4())
        self.created_utc = created_utc or now_utc()
        self.provenance: list[ProvenanceEntry] = list(provenance)
        self.descriptor_sets: dict[str, DescriptorSetInfo] = {}
        self.extensions: dict[str, Extension] = {}
        self._digests: dict[str, Any] = {}
        self._ids: set[str] = set()
        self._count = 0
        self._columns = {c.name: _Column(c.dtype, c.row_shape, _fill(c.dtype))
                         for c in FRAME_COLUMNS}
        self._scores = {name: _Column("float64", (), np.nan) for name in score_names}
        self._image_codecs: set[str] = set()
        self._covariance = _Column("float64", (6, 6), np.nan) if pose_covariance else None
        self.redaction: Redaction | None = None
        self._redaction_counts: dict[str, _Column] = {}
        if redaction is not None:
            self.add_redaction(redaction)
        self._sigma_columns: dict[str, _Column] | None = None  # from the first depth sigma
        version = f"{FORMAT_VERSION[0]}.{FORMAT_VERSION[1]}"
        self._temporary = temporary_path(self.path)
        storage = (Hdf5Writer(self._temporary, version) if self.encoding == "hdf5"
                   else ZipWriter(self._temporary, version))
        self._storage: StorageWriter | None = cast(StorageWriter,
                                                   _NamingFailures(storage, self.path))

    # -- declarations ------------------------------------------------------------------
    def add_camera(self, camera: Camera) -> None:
        """Declare one more camera (frames may use it from now on, e.g. a camera turned with
        a portrait photo); an id already declared must name the same camera."""
        known = self.cameras.get(camera.camera_id)
        if known is not None and known != camera:
            raise FormatError(f"camera {camera.camera_id!r} is already declared, with other "
                              "parameters", requirement="CORE-6",
                              location=f"cameras[{camera.camera_id}]")
        self.cameras[camera.camera_id] = camera

    def add_descriptor_set(self, info: DescriptorSetInfo,
                           params: Mapping[str, ArrayLike] | None = None) -> None:
        """Declare a descriptor set (before any frame) with its query-time parameter arrays."""
        self._require_no_frames("descriptor sets")
        if info.name in self.descriptor_sets:
            raise ValueError(f"descriptor set {info.name!r} declared twice")
        params = dict(params or {})
        if set(params) != set(info.params):
            raise ValueError(f"descriptor set {info.name!r} declares params {list(info.params)} "
                             f"but {sorted(params)} were given")
        storage = self._open()
        self.descriptor_sets[info.name] = info
        for name, value in params.items():
            array = np.asarray(value)
            storage.write_array(f"descriptors/{info.name}/params/{name}", array)
            self._digests[f"descriptors/{info.name}/params/{name}"] = array_digest(array)
        storage.start_matrix(self._matrix_path(info.name), np.dtype(info.dtype), info.card.dim)
        self._digests[self._matrix_path(info.name)] = hashlib.sha256()

    def add_extension(self, extension: Extension,
                      arrays: Mapping[str, ArrayLike] | None = None) -> None:
        """Attach an extension group (JSON data in the manifest plus named arrays)."""
        arrays = dict(arrays or {})
        if set(arrays) != set(extension.arrays):
            raise ValueError(f"extension {extension.name!r} declares arrays "
                             f"{list(extension.arrays)} but {sorted(arrays)} were given")
        if extension.name in self.extensions:
            raise ValueError(f"extension {extension.name!r} added twice")
        storage = self._open()
        self.extensions[extension.name] = extension
        for name, value in arrays.items():
            array = np.asarray(value)
            storage.write_array(f"extensions/{extension.name}/{name}", array)
            self._digests[f"extensions/{extension.name}/{name}"] = array_digest(array)

    def add_redaction(self, record: Redaction) -> None:
        """Record redaction passes (REDACT, since 1.5); appended to those already declared.
        Frames count regions only of the classes declared before them; earlier frames have
        -1 (not examined) for a class declared later."""
        self.redaction = record if self.redaction is None else self.redaction.merged([record])
        for name in self.redaction.classes:
            self._redaction_counts.setdefault(name, _Column("int32", (), NOT_EXAMINED))

    def add_provenance(self, entry: ProvenanceEntry) -> None:
        """Append one operation to the map's history."""
        self.provenance.append(entry)

    # -- frames ------------------------------------------------------------------------
    def add_frame(self, frame: Frame, image: bytes, depth: bytes | None = None,
                  descriptors: Mapping[str, ArrayLike] | None = None,
                  depth_sigma: bytes | None = None) -> int:
        """Append one frame with its image (JPEG, WebP or AVIF: IMG-1), optional depth PNG and
        the 8-bit PNG of that depth's relative uncertainty (DEPTH-5); returns its index."""
        storage = self._open()
        location = f"frames[{frame.frame_id}]"
        if frame.frame_id in self._ids:
            raise FormatError("duplicate frame id", requirement="CORE-5", location=location)
        if frame.session_id not in self.sessions:
            raise FormatError(f"session {frame.session_id!r} is not declared",
                              requirement="CORE-6", location=f"{location}.session_id")
        camera = self._camera(frame.camera_id, f"{location}.camera_id")
        codec = image_codec(image)
        if codec is None:
            raise FormatError("image is not a JPEG, WebP or AVIF stream (no known signature)",
                              requirement="IMG-1", location=f"{location}.image")
        if self.check_blobs:
            _check_image(image, camera, location)
        if (depth is None) != (frame.depth_camera_id is None):
            raise FormatError("a depth blob needs depth_camera_id and depth_unit_m, and they "
                              "need a depth blob", requirement="DEPTH-3", location=location)
        if depth is not None and frame.depth_camera_id is not None:
            depth_camera = self._camera(frame.depth_camera_id, f"{location}.depth_camera_id")
            if self.check_blobs:
                _check_depth(depth, depth_camera, location)
        if depth_sigma is not None:
            if depth is None:
                raise FormatError("a depth sigma needs a depth blob", requirement="DEPTH-5",
                                  location=f"{location}.depth_sigma")
            if self.check_blobs:
                _check_depth_sigma(depth_sigma, depth, location)
        rows = self._descriptor_rows(descriptors or {}, location)
        undeclared = sorted(set(frame.redaction) - set(self._redaction_counts))
        if undeclared:
            raise FormatError(f"frame counts redacted {', '.join(undeclared)} but the map "
                              "declares no redaction of that class (add_redaction first)",
                              requirement="REDACT-3", location=f"{location}.redaction")

        index = self._count
        self._image_codecs.add(codec)
        storage.write_blob("image", index, frame.frame_id, image)
        storage.write_blob("depth", index, frame.frame_id, depth or b"")
        if depth_sigma is not None:
            storage.write_blob("depth_sigma", index, frame.frame_id, depth_sigma)
            if self._sigma_columns is None:
                self._sigma_columns = {c.name: _Column(c.dtype, c.row_shape, _fill(c.dtype))
                                       for c in SIGMA_COLUMNS}
            self._sigma_columns["depth_sigma_nbytes"].set(index, len(depth_sigma))
            self._sigma_columns["depth_sigma_sha256"].set(
                index, np.frombuffer(hashlib.sha256(depth_sigma).digest(), np.uint8))
        for name, row in rows.items():
            path = self._matrix_path(name)
            storage.append_rows(path, row[None, :])
            self._digests[path].update(row.tobytes())
        values = {
            "frame_id": frame.frame_id, "session_id": frame.session_id,
            "camera_id": frame.camera_id, "timestamp_ns": frame.timestamp_ns,
            "time_system": frame.time_system, "t_world_cam": frame.t_world_cam,
            "q_world_cam": frame.q_world_cam, "image_quality": frame.image_quality,
            "image_nbytes": len(image),
            "image_sha256": np.frombuffer(hashlib.sha256(image).digest(), np.uint8),
            "depth_camera_id": frame.depth_camera_id or "",
            "depth_unit_m": np.nan if frame.depth_unit_m is None else frame.depth_unit_m,
            "depth_nbytes": len(depth or b""),
            "depth_sha256": (np.frombuffer(hashlib.sha256(depth).digest(), np.uint8)
                             if depth else np.zeros(SHA256_LEN, np.uint8)),
        }
        for name, value in values.items():
            self._columns[name].set(index, value)
        for name, score in frame.scores.items():
            if name not in self._scores:
                self._scores[name] = _Column("float64", (), np.nan)
            self._scores[name].set(index, float(score))
        for name, count in frame.redaction.items():
            self._redaction_counts[name].set(index, count)
        if frame.pose_covariance is not None:
            if self._covariance is None:
                self._covariance = _Column("float64", (6, 6), np.nan)
            self._covariance.set(index, frame.pose_covariance)
        self._ids.add(frame.frame_id)
        self._count += 1
        return index

    def __len__(self) -> int:
        return self._count

    # -- completion --------------------------------------------------------------------
    def close(self) -> Path:
        """Complete the file and move it into place; returns the target path."""
        storage = self._open()
        self._storage = None
        try:
            manifest = self._finish_arrays(storage)
            payload = canonical_json(manifest.to_dict())
            storage.write_manifest(payload, sha256_hex(payload))
            storage.close()
            replace_atomically(self._temporary, self.path, self.overwrite)
        except BaseException:
            storage.abort()
            self._temporary.unlink(missing_ok=True)
            raise
        if self.encoding == "hdf5":  # reopened here (build, then describe...) without a probe
            remember_written(self.path)
        return self.path

    def abort(self) -> None:
        """Discard everything written so far; the target is left untouched."""
        if self._storage is not None:
            self._storage.abort()
            self._storage = None
        self._temporary.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            if self._storage is not None:
                self.close()
        else:
            self.abort()

    def __del__(self) -> None:
        if getattr(self, "_storage", None) is not None:
            self.abort()

    # -- internals ---------------------------------------------------------------------
    def _open(self) -> StorageWriter:
        if self._storage is None:
            raise RuntimeError(f"{self.path}: writer is already closed")
        return self._storage

    def _require_no_frames(self, what: str) -> None:
        if self._count:
            raise RuntimeError(f"{what} must be declared before the first frame")

    @staticmethod
    def _matrix_path(name: str) -> str:
        return f"descriptors/{name}/matrix"

    def _camera(self, camera_id: str, location: str) -> Camera:
        camera = self.cameras.get(camera_id)
        if camera is None:
            raise FormatError(f"camera {camera_id!r} is not declared", requirement="CORE-6",
                              location=location)
        return camera

    def _descriptor_rows(self, descriptors: Mapping[str, ArrayLike],
                         location: str) -> dict[str, NDArray[np.generic]]:
        missing = set(self.descriptor_sets) - set(descriptors)
        extra = set(descriptors) - set(self.descriptor_sets)
        if missing or extra:
            raise FormatError(f"descriptor sets missing {sorted(missing)}, undeclared "
                              f"{sorted(extra)}", requirement="DESC-2",
                              location=f"{location}.descriptors")
        rows = {}
        for name, value in descriptors.items():
            info = self.descriptor_sets[name]
            row = np.asarray(value, dtype=np.float64).reshape(-1)
            where = f"{location}.descriptors.{name}"
            if row.shape != (info.card.dim,):
                raise FormatError(f"descriptor has {row.size} values, set is {info.card.dim}-D",
                                  requirement="DESC-2", location=where)
            if not np.all(np.isfinite(row)):
                raise FormatError("descriptor has NaN or infinity", requirement="DESC-5",
                                  location=where)
            stored = row.astype(np.dtype(info.dtype).newbyteorder("<"))
            norm = float(np.linalg.norm(stored.astype(np.float64)))
            if info.card.normalization == "l2" and abs(norm - 1.0) > DESCRIPTOR_NORM_TOLERANCE:
                raise FormatError(f"descriptor norm {norm:.4f}; the model card says rows are "
                                  "L2-normalised", requirement="DESC-5", location=where)
            rows[name] = stored
        return rows

    def _finish_arrays(self, storage: StorageWriter) -> Manifest:
        count = self._count
        for name, column in self._columns.items():
            self._write_array(storage, f"frames/{name}", column.array(count))
        index = SpatialIndexInfo(block_size=DEFAULT_BLOCK_SIZE)
        centres = self._columns["t_world_cam"].array(count)
        for path, array in build_spatial_index(centres, index.block_size).items():
            self._write_array(storage, path, array)
        for name, column in sorted(self._scores.items()):
            self._write_array(storage, f"frames/scores/{name}", column.array(count))
        if self._covariance is not None:
            self._write_array(storage, "frames/pose_covariance", self._covariance.array(count))
        for name, column in (self._sigma_columns or {}).items():
            self._write_array(storage, f"frames/{name}", column.array(count))
        for name, column in self._redaction_counts.items():
            self._write_array(storage, f"frames/redaction/{name}", column.array(count))
        digests = {path: value if isinstance(value, str) else value.hexdigest()
                   for path, value in self._digests.items()}
        return Manifest(
            map_id=self.map_id, created_utc=self.created_utc, writer_name="sfmap_format",
            writer_version=__version__, datum=self.datum, frame_count=count,
            cameras=tuple(self.cameras.values()), sessions=tuple(self.sessions.values()),
            descriptor_sets=tuple(self.descriptor_sets.values()),
            provenance=tuple(self.provenance), extensions=tuple(self.extensions.values()),
            score_names=tuple(sorted(self._scores)),
            has_pose_covariance=self._covariance is not None,
            has_depth_sigma=self._sigma_columns is not None, spatial_index=index,
            image_codecs=tuple(c for c in IMAGE_CODECS if c in self._image_codecs),
            redaction=self.redaction, integrity=digests)

    def _write_array(self, storage: StorageWriter, path: str, array: NDArray[np.generic]) -> None:
        storage.write_array(path, array)
        self._digests[path] = array_digest(array)


def _fill(dtype: str) -> Any:
    return np.nan if dtype == "float64" else ("" if dtype == "str" else 0)


class _NamingFailures:
    """A storage writer whose OSErrors (disk full, file too large) name the map being
    written and the way out, instead of a bare ``[Errno 28]`` or the temporary's name."""

    def __init__(self, storage: StorageWriter, target: Path) -> None:
        self._storage, self._target = storage, target

    def __getattr__(self, name: str) -> Any:
        method = getattr(self._storage, name)

        def call(*args: Any, **kwargs: Any) -> Any:
            try:
                return method(*args, **kwargs)
            except OSError as exc:
                raise OSError(exc.errno, f"{self._target}: writing the map failed "
                                         f"({exc.strerror or exc}); free some disk space or "
                                         "write elsewhere (an existing file there is "
                                         "unchanged)") from None
        return call


def _check_image(image: bytes, camera: Camera, location: str) -> None:
    try:
        _, width, height = image_size(image)
    except Exception as exc:  # noqa: BLE001 - any decoder failure means "not an image"
        raise FormatError(f"image is not readable: {exc}", requirement="IMG-1",
                          location=f"{location}.image") from None
    if (width, height) != (camera.width, camera.height):
        raise FormatError(f"image is {width}x{height}, camera {camera.camera_id} is "
                          f"{camera.width}x{camera.height}", requirement="IMG-2",
                          location=f"{location}.image")


def _check_depth(depth: bytes, camera: Camera, location: str) -> None:
    width, height = _grey_png_size(depth, 16, "depth", "DEPTH-1", location)
    if camera.model not in _PINHOLE_MODELS:
        raise FormatError(f"depth camera {camera.camera_id} is {camera.model}; depth grids use "
                          "PINHOLE or SIMPLE_PINHOLE", requirement="DEPTH-4",
                          location=f"{location}.depth_camera_id")
    if (width, height) != (camera.width, camera.height):
        raise FormatError(f"depth grid is {width}x{height}, depth camera {camera.camera_id} is "
                          f"{camera.width}x{camera.height}", requirement="DEPTH-2",
                          location=f"{location}.depth")


def _check_depth_sigma(sigma: bytes, depth: bytes, location: str) -> None:
    size = _grey_png_size(sigma, 8, "depth_sigma", "DEPTH-5", location)
    grid = png_header(depth)[:2]
    if size != grid:
        raise FormatError(f"depth sigma is {size[0]}x{size[1]}, its depth grid "
                          f"{grid[0]}x{grid[1]}", requirement="DEPTH-5",
                          location=f"{location}.depth_sigma")


def _grey_png_size(data: bytes, bits: int, field: str, requirement: str, location: str
                   ) -> tuple[int, int]:
    """``(width, height)`` of a greyscale PNG of ``bits`` bits, else a FormatError."""
    try:
        width, height, bit_depth, colour = png_header(data)
    except ValueError as exc:
        raise FormatError(f"{field} is not a PNG: {exc}", requirement=requirement,
                          location=f"{location}.{field}") from None
    if bit_depth != bits or colour != 0:
        raise FormatError(f"{field} PNG is {bit_depth}-bit colour type {colour}, expected "
                          f"{bits}-bit greyscale", requirement=requirement,
                          location=f"{location}.{field}")
    return width, height
