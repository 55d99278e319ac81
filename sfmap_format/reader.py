"""Reading maps: :func:`open_map` detects the encoding and returns a :class:`SfMap`.

Opening reads the manifest and the frame table (metadata only); images, depth grids and
descriptor rows are read on demand, one frame at a time. A map opened with ``lazy=True``
reads its frame table only when first used, and :meth:`SfMap.frame_table` with rows reads
just those rows: with the stored spatial index (since 1.3), a query on a map of millions of
frames reads the index's order (8 bytes a frame, checked once) and a few thousand rows.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Self, TypeVar

import numpy as np
from numpy.typing import NDArray

from ._hdf5 import Hdf5Reader, is_hdf5
from ._layout import FRAME_COLUMNS, OPTIONAL_COLUMNS, SIGMA_COLUMNS, ColumnSpec, StorageReader
from ._zip import ReadLimits, ZipReader, is_zip
from .codecs import (
    ImageSizeError,
    counts_to_depth,
    counts_to_sigma,
    decode_depth_png,
    decode_image,
    decode_sigma_png,
)
from .errors import FormatError, MapNotFoundError, NotAnSfmapFileError, SfmapError
from .manifest import Manifest
from .model import Camera, Datum, DescriptorSetInfo, Extension, Frame, ProvenanceEntry, Session
from .spatial import BLOCKS, SpatialIndex

T = TypeVar("T")

__all__ = ["DepthGrid", "FrameTable", "SfMap", "open_map", "open_storage"]


def open_storage(path: Path, limits: ReadLimits | None = None) -> StorageReader:
    """The encoding-specific reader for ``path`` (HDF5 or zip, by content, not by name)."""
    if not path.exists():
        raise MapNotFoundError("no such file", path=str(path))
    if path.is_dir():
        raise NotAnSfmapFileError("is a directory, not a map file", path=str(path))
    if is_hdf5(path):
        return Hdf5Reader(path)
    if is_zip(path):
        return ZipReader(path, limits)
    raise NotAnSfmapFileError("not an sfmap file (neither HDF5 nor zip)", requirement="CORE-1",
                              path=str(path))


@dataclass(frozen=True)
class FrameTable:
    """The frame table as columns (one row per frame, in file order)."""

    frame_id: NDArray[np.str_]
    session_id: NDArray[np.str_]
    camera_id: NDArray[np.str_]
    timestamp_ns: NDArray[np.int64]
    time_system: NDArray[np.str_]
    t_world_cam: NDArray[np.float64]
    q_world_cam: NDArray[np.float64]
    image_quality: NDArray[np.int16]
    image_nbytes: NDArray[np.int64]
    image_sha256: NDArray[np.uint8]
    depth_camera_id: NDArray[np.str_]
    depth_unit_m: NDArray[np.float64]
    depth_nbytes: NDArray[np.int64]
    depth_sha256: NDArray[np.uint8]
    scores: dict[str, NDArray[np.float64]]
    pose_covariance: NDArray[np.float64] | None = None
    #: Depth-sigma blob sizes and digests (DEPTH-5); None in maps without depth sigmas.
    depth_sigma_nbytes: NDArray[np.int64] | None = None
    depth_sigma_sha256: NDArray[np.uint8] | None = None
    #: Regions replaced per redaction class, -1 where not examined (REDACT-3, since 1.5).
    redaction: dict[str, NDArray[np.int32]] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.frame_id.shape[0])

    def take(self, rows: NDArray[np.intp]) -> FrameTable:
        """The rows ``rows`` of every column, in that order."""
        columns: dict[str, Any] = {name: (None if value is None else value[rows])
                                   for name, value in vars(self).items()
                                   if name not in ("scores", "redaction")}
        return FrameTable(**columns, scores={k: v[rows] for k, v in self.scores.items()},
                          redaction={k: v[rows] for k, v in self.redaction.items()})

    def redacted(self) -> NDArray[np.bool_]:
        """Frames whose image was examined for every redaction class the map declares
        (all False in a map without redaction)."""
        if not self.redaction:
            return np.zeros(len(self), bool)
        return np.all([v >= 0 for v in self.redaction.values()], axis=0)

    @property
    def T_world_cam(self) -> NDArray[np.float64]:
        """Camera-to-world poses of all frames (N, 4, 4)."""
        from .pose import pose_matrix
        return pose_matrix(self.t_world_cam, self.q_world_cam)

    @property
    def has_depth(self) -> NDArray[np.bool_]:
        return self.depth_nbytes > 0

    def arrays(self) -> dict[str, NDArray[np.generic]]:
        """Every loaded column by its logical path (``frames/t_world_cam``, ...)."""
        out = {f"frames/{spec.name}": getattr(self, spec.name) for spec in FRAME_COLUMNS}
        out.update({f"frames/scores/{name}": values for name, values in self.scores.items()})
        out.update({f"frames/redaction/{k}": values for k, values in self.redaction.items()})
        if self.pose_covariance is not None:
            out["frames/pose_covariance"] = self.pose_covariance
        for spec in SIGMA_COLUMNS:
            if getattr(self, spec.name) is not None:
                out[f"frames/{spec.name}"] = getattr(self, spec.name)
        return out

    @property
    def has_depth_sigma(self) -> NDArray[np.bool_]:
        if self.depth_sigma_nbytes is None:
            return np.zeros(len(self), bool)
        return self.depth_sigma_nbytes > 0


@dataclass(frozen=True)
class DepthGrid:
    """A frame's depth: ``uint16`` counts, their unit, and the grid's own pinhole camera."""

    counts: NDArray[np.uint16]
    unit_m: float
    camera: Camera

    @property
    def metres(self) -> NDArray[np.float32]:
        """Depth in metres with NaN for invalid cells."""
        return counts_to_depth(self.counts, self.unit_m)

    @property
    def valid(self) -> NDArray[np.bool_]:
        return self.counts > 0


class SfMap:
    """An open map file. Use :func:`open_map`; close it, or use it as a context manager."""

    def __init__(self, path: Path, storage: StorageReader, manifest: Manifest,
                 frames: FrameTable | None = None) -> None:
        self.path = path
        self._storage = storage
        self.manifest = manifest
        self._frames = frames
        self._index: dict[str, int] | None = None
        self._spatial: SpatialIndex | None = None
        #: Rows read by the last ``frame_table(rows)`` of a lazy map: their index there.
        self._partial: tuple[dict[int, int], FrameTable] | None = None

    @property
    def frames(self) -> FrameTable:
        """The whole frame table (a map opened lazily reads and checks it on first use)."""
        if self._frames is None:
            self._frames = self._checked_rows(None)
        return self._frames

    def frame_table(self, rows: NDArray[np.intp] | list[int] | None = None) -> FrameTable:
        """The frame table, or only the rows ``rows`` in their order: taken from memory once
        the table is loaded, else read from the file (just those rows)."""
        if rows is None:
            return self.frames
        rows = np.asarray(rows, np.intp).reshape(-1)
        if len(rows) and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"{self.path}: frame index outside 0..{len(self) - 1}")
        if self._frames is not None:
            return self._frames.take(rows)
        unique, inverse = np.unique(rows, return_inverse=True)
        table = self._checked_rows(unique)
        # Frames, blobs and depth of these rows are now served without the whole table.
        self._partial = ({int(r): k for k, r in enumerate(unique.tolist())}, table)
        return table if len(unique) == len(rows) and np.all(unique == rows) \
            else table.take(inverse)

    def _row(self, i: int) -> tuple[FrameTable, int]:
        """The table holding row ``i`` and its index there: the whole table once loaded, or
        the rows of the last ``frame_table(rows)`` of a lazy map that include ``i``."""
        if self._frames is None and self._partial is not None and i in self._partial[0]:
            return self._partial[1], self._partial[0][i]
        return self.frames, i

    def column(self, name: str, rows: NDArray[np.intp] | None = None) -> NDArray[np.generic]:
        """One frame-table column (``"session_id"``, ``"scores/freshness"``,
        ``"redaction/faces"``, ...), whole or
        at the ascending, unique ``rows``: from memory once the table is loaded, else only
        those rows are read (shape and dtype checked, not the table's invariants)."""
        group, _, key = name.partition("/")
        if group == "scores" and key not in self.manifest.score_names:
            raise KeyError(f"{self.path}: no score {key!r}")
        redaction = self.manifest.redaction
        if group == "redaction" and key not in (redaction.classes if redaction else ()):
            raise KeyError(f"{self.path}: no redaction class {key!r}")
        if self._frames is not None or rows is None:
            values = (getattr(self.frames, group)[key] if key else getattr(self.frames, name))
            return values if rows is None else values[rows]
        spec = {"scores": ColumnSpec(name, "float64"),
                "redaction": ColumnSpec(name, "int32")}.get(group) if key else next(
            (c for c in FRAME_COLUMNS + SIGMA_COLUMNS + OPTIONAL_COLUMNS if c.name == name), None)
        if spec is None:
            raise KeyError(f"{self.path}: no frame column {name!r}")
        return _column(self._storage, f"frames/{name}", spec.dtype,
                       (len(self),) + spec.row_shape, np.asarray(rows, np.intp))

    def _checked_rows(self, rows: NDArray[np.intp] | None) -> FrameTable:
        try:
            table = read_frame_table(self._storage, self.manifest, rows)
            _check_usable(table, self.manifest)
        except FormatError as exc:
            exc.path = exc.path or str(self.path)
            raise
        return table

    @property
    def spatial_index(self) -> SpatialIndex | None:
        """The stored spatial index (since 1.3), or None for maps without one."""
        if self._spatial is None and self.manifest.spatial_index is not None:
            self._spatial = SpatialIndex(self._storage, self.manifest.spatial_index,
                                         len(self), str(self.path),
                                         self.manifest.integrity.get(BLOCKS))
        return self._spatial

    # -- metadata ----------------------------------------------------------------------
    @property
    def encoding(self) -> str:
        return self._storage.encoding

    @property
    def map_id(self) -> str:
        return self.manifest.map_id

    @property
    def datum(self) -> Datum:
        return self.manifest.datum

    @property
    def cameras(self) -> dict[str, Camera]:
        return {c.camera_id: c for c in self.manifest.cameras}

    @property
    def sessions(self) -> dict[str, Session]:
        return {s.session_id: s for s in self.manifest.sessions}

    @property
    def descriptor_sets(self) -> dict[str, DescriptorSetInfo]:
        return {d.name: d for d in self.manifest.descriptor_sets}

    @property
    def provenance(self) -> tuple[ProvenanceEntry, ...]:
        return self.manifest.provenance

    @property
    def extensions(self) -> dict[str, Extension]:
        return {e.name: e for e in self.manifest.extensions}

    def __len__(self) -> int:
        return self.manifest.frame_count

    def index_of(self, frame: int | str) -> int:
        """Row index of a frame given by index or by frame id."""
        if isinstance(frame, (int, np.integer)):
            if not 0 <= frame < len(self):
                raise IndexError(f"{self.path}: frame index {frame} outside 0..{len(self) - 1}")
            return int(frame)
        if self._index is None:
            self._index = {str(fid): i for i, fid in enumerate(self.frames.frame_id)}
        try:
            return self._index[frame]
        except KeyError:
            raise KeyError(f"{self.path}: no frame with id {frame!r}") from None

    def frame(self, frame: int | str) -> Frame:
        """The metadata of one frame as a :class:`~sfmap_format.model.Frame`."""
        t, i = self._row(self.index_of(frame))
        depth_camera = str(t.depth_camera_id[i]) or None
        cov = None if t.pose_covariance is None or np.isnan(t.pose_covariance[i]).all() \
            else t.pose_covariance[i]
        return Frame(frame_id=str(t.frame_id[i]), session_id=str(t.session_id[i]),
                     camera_id=str(t.camera_id[i]), timestamp_ns=int(t.timestamp_ns[i]),
                     time_system=str(t.time_system[i]), t_world_cam=t.t_world_cam[i],
                     q_world_cam=t.q_world_cam[i], pose_covariance=cov,
                     scores={k: float(v[i]) for k, v in t.scores.items() if np.isfinite(v[i])},
                     redaction={k: int(v[i]) for k, v in t.redaction.items() if v[i] >= 0},
                     image_quality=int(t.image_quality[i]), depth_camera_id=depth_camera,
                     depth_unit_m=float(t.depth_unit_m[i]) if depth_camera else None)

    # -- blobs -------------------------------------------------------------------------
    def image_bytes(self, frame: int | str) -> bytes:
        """The frame's image bytes (JPEG, WebP or AVIF: the manifest's ``image_codecs``),
        exactly as stored (size and SHA-256 checked, INT-3)."""
        i = self.index_of(frame)
        return self._checked_blob("image", i)

    def image(self, frame: int | str) -> NDArray[np.uint8]:
        """The frame's decoded image, ``(H, W)`` grey or ``(H, W, 3)`` RGB ``uint8``."""
        i = self.index_of(frame)
        data = self.image_bytes(i)
        problem = self.manifest.undeclared_codec(data)
        if problem:
            t, k = self._row(i)
            raise FormatError(problem, requirement="IMG-4",
                              location=f"frames[{t.frame_id[k]}].image", path=str(self.path))
        codecs = self.manifest.decodable_image_codecs
        t, k = self._row(i)
        camera = self.cameras.get(str(t.camera_id[k]))
        size = None if camera is None else (camera.width, camera.height)
        return self._decoded(lambda blob: decode_image(blob, codecs, size), data, i, "image")

    def depth_bytes(self, frame: int | str) -> bytes:
        """The frame's depth PNG bytes, or ``b""`` when it has no depth (checked, INT-3)."""
        i = self.index_of(frame)
        t, k = self._row(i)
        if t.depth_nbytes[k] == 0:
            return b""
        return self._checked_blob("depth", i)

    def depth(self, frame: int | str) -> DepthGrid | None:
        """The frame's depth grid, or None when the frame has no depth."""
        i = self.index_of(frame)
        data = self.depth_bytes(i)
        if not data:
            return None
        t, k = self._row(i)
        camera = self.cameras.get(str(t.depth_camera_id[k]))
        if camera is None:
            raise FormatError("depth camera is not declared", requirement="CORE-6",
                              location=f"frames[{t.frame_id[k]}].depth_camera_id",
                              path=str(self.path))
        counts = self._decoded(decode_depth_png, data, i, "depth")
        return DepthGrid(counts, float(t.depth_unit_m[k]), camera)

    def depth_sigma_bytes(self, frame: int | str) -> bytes:
        """The frame's depth-sigma PNG bytes, or ``b""`` when it has none (checked, INT-3)."""
        i = self.index_of(frame)
        t, k = self._row(i)
        if not t.has_depth_sigma[k]:
            return b""
        return self._checked_blob("depth_sigma", i)

    def depth_sigma(self, frame: int | str) -> NDArray[np.float32] | None:
        """Relative 1-sigma uncertainty ``sigma_z / z`` of each depth cell (NaN unknown), or
        None when the frame has no depth sigma (DEPTH-5)."""
        i = self.index_of(frame)
        data = self.depth_sigma_bytes(i)
        if not data:
            return None
        return counts_to_sigma(self._decoded(decode_sigma_png, data, i, "depth_sigma"))

    def _checked_blob(self, kind: Literal["image", "depth", "depth_sigma"], i: int) -> bytes:
        """A blob whose size and digest match the frame table; a FormatError otherwise."""
        t, k = self._row(i)
        frame_id = str(t.frame_id[k])
        data = self._storage.read_blob(kind, i, frame_id)
        sizes = getattr(t, f"{kind}_nbytes")
        digests = getattr(t, f"{kind}_sha256")
        if len(data) != int(sizes[k]) or hashlib.sha256(data).digest() != bytes(digests[k]):
            raise FormatError(f"{kind} blob does not match its size and checksum (damaged "
                              "file)", requirement="INT-3", location=f"frames[{frame_id}].{kind}",
                              path=str(self.path))
        return data

    def _decoded(self, decode: Callable[[bytes], T], data: bytes, i: int, kind: str) -> T:
        """``decode(data)``; a codec failure becomes a FormatError naming frame and field."""
        try:
            return decode(data)
        except SfmapError:
            raise
        except Exception as exc:  # noqa: BLE001 - codecs raise many kinds on bad bytes
            t, k = self._row(i)
            requirement = "IMG-2" if isinstance(exc, ImageSizeError) else {
                "image": "IMG-1", "depth": "DEPTH-1"}.get(kind, "DEPTH-5")
            raise FormatError(f"{kind} cannot be decoded: {exc}", requirement=requirement,
                              location=f"frames[{t.frame_id[k]}].{kind}",
                              path=str(self.path)) from None

    # -- descriptors and extensions ---------------------------------------------------
    def descriptors(self, name: str) -> NDArray[np.generic]:
        """The ``N x D`` matrix of a descriptor set, read lazily (HDF5 dataset or memory map)."""
        if name not in self.descriptor_sets:
            known = ", ".join(self.descriptor_sets) or "none"
            raise KeyError(f"{self.path}: no descriptor set {name!r} (the map has: {known})")
        path = f"descriptors/{name}/matrix"
        matrix = self._storage.lazy_array(path)
        info = self.descriptor_sets[name]
        expected = (len(self), info.card.dim)
        if tuple(matrix.shape) != expected or np.dtype(matrix.dtype) != np.dtype(info.dtype):
            raise FormatError(f"matrix is {matrix.dtype} {tuple(matrix.shape)}, the manifest "
                              f"says {info.dtype} {expected}", requirement="DESC-2",
                              location=path, path=str(self.path))
        return matrix

    def descriptor_rows(self, name: str, rows: NDArray[np.intp]) -> NDArray[np.generic]:
        """Only the rows ``rows`` (ascending) of a descriptor set's matrix."""
        self.descriptors(name)  # the set exists
        return self._storage.read_rows(f"descriptors/{name}/matrix",
                                       np.asarray(rows, np.intp))

    def descriptor_params(self, name: str) -> dict[str, NDArray[np.generic]]:
        """The query-time parameter arrays of a descriptor set (e.g. codebook, PCA)."""
        info = self.descriptor_sets[name]
        return {p: self._storage.read_array(f"descriptors/{name}/params/{p}") for p in info.params}

    def stored_nbytes(self, path: str) -> int:
        """Bytes the logical array ``path`` (e.g. ``descriptors/<set>/matrix``) takes in the
        file as stored, compressed where it is."""
        return self._storage.stored_nbytes(path)

    def extension_arrays(self, name: str) -> dict[str, NDArray[np.generic]]:
        ext = self.extensions[name]
        return {a: self._storage.read_array(f"extensions/{name}/{a}") for a in ext.arrays}

    # -- lifecycle ---------------------------------------------------------------------
    def close(self) -> None:
        self._storage.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"SfMap({str(self.path)!r}, encoding={self.encoding!r}, frames={len(self)}, "
                f"version={self.manifest.version_string})")


def read_frame_table(storage: StorageReader, manifest: Manifest,
                     rows: NDArray[np.intp] | None = None) -> FrameTable:
    """Load and shape-check every frame column (spec CORE-3), or only the rows ``rows``
    (ascending, unique) of each."""
    count = manifest.frame_count
    specs = FRAME_COLUMNS + (SIGMA_COLUMNS if manifest.has_depth_sigma else ())
    columns: dict[str, Any] = {spec.name: _column(storage, f"frames/{spec.name}", spec.dtype,
                                                  (count,) + spec.row_shape, rows)
                               for spec in specs}
    scores = {name: _column(storage, f"frames/scores/{name}", "float64", (count,), rows)
              for name in manifest.score_names}
    covariance = (_column(storage, "frames/pose_covariance", "float64", (count, 6, 6), rows)
                  if manifest.has_pose_covariance else None)
    classes = manifest.redaction.classes if manifest.redaction is not None else ()
    redaction = {name: np.asarray(_column(storage, f"frames/redaction/{name}", "int32",
                                          (count,), rows), np.int32) for name in classes}
    return FrameTable(**columns, scores=scores, pose_covariance=covariance, redaction=redaction)


def _column(storage: StorageReader, path: str, dtype: str, shape: tuple[int, ...],
            rows: NDArray[np.intp] | None = None) -> NDArray[Any]:
    if rows is None:
        array = storage.read_array(path)
    else:
        stored = storage.array_shape(path)
        if stored != shape:
            raise FormatError(f"expected shape {shape}, found {stored}", requirement="CORE-3",
                              location=path)
        array = storage.read_rows(path, rows)
        shape = (len(rows),) + shape[1:]
    if dtype == "str":
        if array.dtype.kind != "U" and not (array.size == 0):
            raise FormatError(f"expected a string column, found {array.dtype}",
                              requirement="CORE-3", location=path)
        array = array.astype(str)
    elif array.dtype != np.dtype(dtype):
        raise FormatError(f"expected dtype {dtype}, found {array.dtype}", requirement="CORE-3",
                          location=path)
    if array.shape != shape:
        raise FormatError(f"expected shape {shape}, found {array.shape}", requirement="CORE-3",
                          location=path)
    return array


def _check_usable(frames: FrameTable, manifest: Manifest) -> None:
    """The invariants every tool relies on (POSE-1, POSE-2, CORE-6), checked on open so that
    a damaged map is one error naming the frame, not a failure deep inside a tool."""
    from .pose import QUAT_NORM_TOLERANCE

    ids = frames.frame_id
    finite = np.isfinite(frames.t_world_cam).all(axis=1) & np.isfinite(frames.q_world_cam).all(1)
    bad = np.flatnonzero(~finite)
    if len(bad):
        raise FormatError("pose contains NaN or infinity", requirement="POSE-1",
                          location=f"frames[{ids[bad[0]]}].t_world_cam")
    norms = np.linalg.norm(frames.q_world_cam, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > QUAT_NORM_TOLERANCE)
    if len(bad):
        raise FormatError(f"quaternion norm is {norms[bad[0]]:.6g}, expected 1",
                          requirement="POSE-2", location=f"frames[{ids[bad[0]]}].q_world_cam")
    declared = {"session": {x.session_id for x in manifest.sessions},
                "camera": {c.camera_id for c in manifest.cameras}}
    for what, column in (("session", frames.session_id), ("camera", frames.camera_id)):
        bad = np.flatnonzero(~np.isin(column, sorted(declared[what])))
        if len(bad):
            raise FormatError(f"{what} {str(column[bad[0]])!r} is not declared in the manifest",
                              requirement="CORE-6", location=f"frames[{ids[bad[0]]}].{what}_id")


def open_map(path: str | os.PathLike[str], limits: ReadLimits | None = None, *,
             lazy: bool = False) -> SfMap:
    """Open a map file (either encoding) and read its metadata.

    ``lazy`` defers the frame table until first used (``SfMap.frames``), so that opening a
    map of millions of frames for one query reads the manifest only; its problems then
    surface when the rows are read.

    Raises :class:`~sfmap_format.errors.MapNotFoundError`,
    :class:`~sfmap_format.errors.NotAnSfmapFileError` or a
    :class:`~sfmap_format.errors.FormatError` subclass naming the requirement broken. Full
    checks (checksums, blob decoding) are :func:`sfmap_format.validate`'s job.
    """
    path = Path(path)
    storage = open_storage(path, limits)
    try:
        manifest = Manifest.from_json(storage.manifest_bytes())
        frames = None
        if not lazy:
            frames = read_frame_table(storage, manifest)
            _check_usable(frames, manifest)
    except FormatError as exc:
        storage.close()
        exc.path = exc.path or str(path)
        raise
    except BaseException:
        storage.close()
        raise
    return SfMap(path, storage, manifest, frames)
