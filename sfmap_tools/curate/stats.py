"""Map statistics: storage breakdown, road length covered, MB per km and frame spacing.

Coverage (the denominator of MB per km) follows the paper's "non-repeating one-way road"
definition: each session's trajectory (frames in time order) is sampled every ``step_m``; a
sample counts towards the covered length unless some part of the map passed within one grid
cell (``cell_m``, horizontal E/N grid, 3x3 neighbourhood) more than ``repeat_after_m`` of path
earlier. Repeated passes, in the same or another session, are therefore counted once, while
the samples of a single pass always count. Jumps longer than ``max_gap_m`` between consecutive
frames are not road and are skipped. Maps with a ``local`` datum use the horizontal plane of
:mod:`sfmap_tools.georef.horizontal` (their cameras' up axis, else their principal plane),
and report lengths in metres only when the datum says the scale is metric.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sfmap_format import FrameTable, Redaction, SfMap

from ..georef.horizontal import horizontal_plane

__all__ = ["Coverage", "StorageBreakdown", "coverage", "map_summary", "storage_breakdown",
           "trajectory_coverage"]


@dataclass(frozen=True)
class StorageBreakdown:
    """Bytes by part, as the paper's storage table splits them."""

    images: int
    depth: int
    #: Descriptor rows and set parameters together.
    descriptors: int
    metadata: int
    file: int
    #: Depth-sigma blobs (DEPTH-5), 0 in maps without them.
    depth_sigma: int = 0
    #: The part of ``descriptors`` a map pays once (codebooks, projections), not per frame.
    descriptor_params: int = 0

    @property
    def total(self) -> int:
        return self.images + self.depth + self.depth_sigma + self.descriptors + self.metadata

    @property
    def descriptor_rows(self) -> int:
        return self.descriptors - self.descriptor_params


@dataclass(frozen=True)
class Coverage:
    road_length_m: float
    mean_spacing_m: float | None      # covered length / frames
    mean_nn_distance_m: float | None  # mean distance of each frame to its nearest other frame


def storage_breakdown(sfmap: SfMap) -> StorageBreakdown:
    """Blob and descriptor-row bytes from the frame table and the sets' shapes, parameter
    bytes as stored; metadata is the rest of the file."""
    images = int(sfmap.frames.image_nbytes.sum())
    depth = int(sfmap.frames.depth_nbytes.sum())
    sigma = int(0 if sfmap.frames.depth_sigma_nbytes is None
                else sfmap.frames.depth_sigma_nbytes.sum())
    # Rows by their size (HDF5 pads a matrix to whole chunks: that is the container's,
    # counted in metadata); parameters as stored (a zip deflates them).
    rows = params = 0
    for name, info in sfmap.descriptor_sets.items():
        rows += len(sfmap) * info.card.dim * np.dtype(info.dtype).itemsize
        params += sum(sfmap.stored_nbytes(f"descriptors/{name}/params/{p}")
                      for p in info.params)
    file_size = sfmap.path.stat().st_size
    metadata = max(file_size - images - depth - sigma - rows - params, 0)
    return StorageBreakdown(images=images, depth=depth, depth_sigma=sigma,
                            descriptors=rows + params, descriptor_params=params,
                            metadata=metadata, file=file_size)


def _trajectory_samples(positions: NDArray[np.float64], step_m: float,
                        max_gap_m: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Points every ``step_m`` along a polyline and their step lengths (gaps skipped)."""
    starts, deltas = positions[:-1], np.diff(positions, axis=0)
    lengths = np.linalg.norm(deltas, axis=1)
    keep = (lengths > 0) & (lengths <= max_gap_m)
    starts, deltas, lengths = starts[keep], deltas[keep], lengths[keep]
    counts = np.maximum(np.ceil(lengths / step_m).astype(np.int64), 1)
    segment = np.repeat(np.arange(len(counts)), counts)
    offsets = np.arange(len(segment)) - np.repeat(np.cumsum(counts) - counts, counts)
    fractions = (offsets + 0.5) / counts[segment]
    points = starts[segment] + fractions[:, None] * deltas[segment]
    return points.reshape(-1, positions.shape[1]), (lengths / counts)[segment]


def coverage(sfmap: SfMap, cell_m: float = 2.0, step_m: float = 0.5,
             repeat_after_m: float = 30.0, max_gap_m: float = 100.0) -> Coverage:
    """Road length covered by the map's frames, repeated passes counted once (see module doc)."""
    frames = sfmap.frames
    return trajectory_coverage(frames.T_world_cam, frames.session_id, frames.timestamp_ns,
                               sfmap.datum.is_geodetic, cell_m, step_m, repeat_after_m,
                               max_gap_m)


def trajectory_coverage(T_world_cam: NDArray[np.float64], session_id: NDArray[np.str_],
                        timestamp_ns: NDArray[np.int64], geodetic: bool, cell_m: float = 2.0,
                        step_m: float = 0.5, repeat_after_m: float = 30.0,
                        max_gap_m: float = 100.0) -> Coverage:
    """:func:`coverage` of frames given as columns (e.g. several maps before a merge)."""
    xy = _horizontal(np.asarray(T_world_cam, float), geodetic)
    samples, lengths = [], []
    first_time = {s: timestamp_ns[session_id == s].min() for s in np.unique(session_id)}
    for session in sorted(first_time, key=lambda s: (first_time[s], s)):
        rows = np.flatnonzero(session_id == session)
        rows = rows[np.argsort(timestamp_ns[rows], kind="stable")]
        points, step_lengths = _trajectory_samples(xy[rows], step_m, max_gap_m)
        samples.append(points)
        lengths.append(step_lengths)
    points = np.concatenate(samples) if samples else np.zeros((0, 2))
    step_lengths = np.concatenate(lengths) if lengths else np.zeros(0)
    if len(points) == 0:
        road = 0.0
    else:
        path_s = np.cumsum(step_lengths)
        cells = np.floor(points / cell_m).astype(np.int64)
        keys, inverse = np.unique(_cell_key(cells), return_inverse=True)
        first_visit = np.full(len(keys), np.inf)
        np.minimum.at(first_visit, inverse.reshape(-1), path_s)
        earliest = np.full(len(points), np.inf)
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                query = _cell_key(cells + np.array([dx, dy]))
                position = np.minimum(np.searchsorted(keys, query), len(keys) - 1)
                visit = np.where(keys[position] == query, first_visit[position], np.inf)
                earliest = np.minimum(earliest, visit)
        repeated = earliest < path_s - repeat_after_m
        road = float(step_lengths[~repeated].sum())
    positions = np.asarray(T_world_cam, float)[:, :3, 3]
    count = len(positions)
    nn = None
    if count >= 2:
        distances, _ = cKDTree(positions).query(positions, k=2)
        nn = float(distances[:, 1].mean())
    return Coverage(road_length_m=road, mean_spacing_m=road / count if count and road else None,
                    mean_nn_distance_m=nn)


def _horizontal(T_world_cam: NDArray[np.float64], geodetic: bool) -> NDArray[np.float64]:
    """Horizontal coordinates of the camera centres (:mod:`sfmap_tools.georef.horizontal`); a local
    frame whose up axis cannot be told falls back to its positions' two principal axes."""
    positions = T_world_cam[:, :3, 3]
    if len(positions) == 0:
        return positions[:, :2]
    try:
        return horizontal_plane(T_world_cam, geodetic).project(positions)
    except ValueError:
        centred = positions - positions.mean(axis=0)
        _, _, axes = np.linalg.svd(centred, full_matrices=False)
        return centred @ axes[:2].T if len(axes) >= 2 else centred[:, :2]


def _cell_key(cells: NDArray[np.int64]) -> NDArray[np.int64]:
    """One int64 per (east, north) cell; order-preserving for |index| < 2**31."""
    return cells[:, 0] * (1 << 32) + cells[:, 1]


def map_summary(sfmap: SfMap) -> dict[str, Any]:
    """Everything ``sfmap info`` reports, as a JSON-ready dict."""
    frames = sfmap.frames
    storage = storage_breakdown(sfmap)
    cover = coverage(sfmap)
    km = cover.road_length_m / 1000.0
    extent = None
    if len(frames):
        lo, hi = frames.t_world_cam.min(axis=0), frames.t_world_cam.max(axis=0)
        extent = {"enu_min_m": lo.round(3).tolist(), "enu_max_m": hi.round(3).tolist()}
        if sfmap.datum.is_geodetic:
            from sfmap_format.geodesy import enu2geodetic

            lat, lon, _ = enu2geodetic(frames.t_world_cam, *sfmap.datum.origin,
                                       crs=sfmap.datum.crs)
            extent.update(min_lat=float(lat.min()), min_lon=float(lon.min()),
                          max_lat=float(lat.max()), max_lon=float(lon.max()))
    sessions = []
    for session in sfmap.manifest.sessions:
        rows = frames.session_id == session.session_id
        sessions.append({**session.to_dict(), "frames": int(rows.sum())})
    return {
        "path": str(sfmap.path),
        "encoding": sfmap.encoding,
        "format_version": sfmap.manifest.version_string,
        "map_id": sfmap.map_id,
        "created_utc": sfmap.manifest.created_utc,
        "writer": f"{sfmap.manifest.writer_name} {sfmap.manifest.writer_version}",
        "frames": len(frames),
        "frames_with_depth": int(frames.has_depth.sum()),
        "frames_with_depth_sigma": int(frames.has_depth_sigma.sum()),
        "datum": sfmap.datum.to_dict(),
        "extent": extent,
        "cameras": [c.to_dict() for c in sfmap.manifest.cameras],
        "sessions": sessions,
        "descriptor_sets": [{"name": d.name, "model": d.card.describe(), "dtype": d.dtype,
                             "dim": d.card.dim, "params": list(d.params)}
                            for d in sfmap.manifest.descriptor_sets],
        "extensions": [{"name": e.name, "must_understand": e.must_understand}
                       for e in sfmap.manifest.extensions],
        "provenance": [{"operation": p.operation, "time_utc": p.time_utc, "tool": p.tool}
                       for p in sfmap.provenance],
        "storage_bytes": {**asdict(storage), "descriptor_rows": storage.descriptor_rows,
                          "total": storage.total},
        "bytes_per_frame": storage.file / len(frames) if len(frames) else None,
        "bytes_per_frame_by_part": {
            part: getattr(storage, part) / len(frames)
            for part in ("images", "depth", "depth_sigma", "descriptor_rows", "metadata")
        } if len(frames) else None,
        "image_codecs": list(sfmap.manifest.image_codecs),
        "redaction": redaction_summary(sfmap.manifest.redaction, frames),
        "scale": "metric" if sfmap.datum.is_metric else "unknown",
        "road_length_m": cover.road_length_m if sfmap.datum.is_metric else None,
        "road_length_map_units": None if sfmap.datum.is_metric else cover.road_length_m,
        "mb_per_km": storage.file / 1e6 / km if km > 0 and sfmap.datum.is_metric else None,
        # What a 1 km map at this map's density would weigh: what grows with the frames per
        # km, plus the descriptor parameters once (a short map's MB/km overstates it).
        "mb_per_km_projected": ((storage.file - storage.descriptor_params) / km
                                + storage.descriptor_params) / 1e6
        if km > 0 and sfmap.datum.is_metric else None,
        "mean_spacing_m": cover.mean_spacing_m if sfmap.datum.is_metric else None,
        "mean_nn_distance_m": cover.mean_nn_distance_m if sfmap.datum.is_metric else None,
    }


def redaction_summary(record: Redaction | None, frames: FrameTable) -> dict[str, Any] | None:
    """What ``info`` says of a map's redaction (spec REDACT): per class the frames examined
    and the regions replaced, and each pass's method, margin and detectors; None without."""
    if record is None:
        return None
    return {
        "frames_redacted": int(frames.redacted().sum()),
        "classes": {name: {"frames_examined": int((counts >= 0).sum()),
                           "regions": int(counts[counts > 0].sum())}
                    for name, counts in frames.redaction.items()},
        "passes": [p.to_dict() for p in record.passes],
    }
