"""Build a map file from mapping output (``sfmap build``).

Importers (:mod:`sfmap_tools.importers`, one module each) turn a source folder into posed
frames; :func:`build` encodes images as JPEG, reduces each frame's depth to the coarse grid,
checks every frame and writes the map atomically, counting every frame it could not use with
the reason.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import (
    Camera,
    Datum,
    FormatError,
    Frame,
    MapWriter,
    ProvenanceEntry,
)
from sfmap_format.codecs import (
    DEFAULT_JPEG_QUALITY,
    depth_to_counts,
    encode_depth_png,
    encode_jpeg,
    encode_sigma_png,
    sigma_to_counts,
)
from sfmap_format.pose import is_rotation_matrix, pose_parts
from sfmap_format.writer import now_utc

from .common.imageio import decode_image_bytes, image_header, read_image
from .depth.fill import GridDepth
from .depth.grids import DEFAULT_GRID_SCALE, grid_camera, points_to_grid
from .georef.estimate import GeorefError, GeorefOptions, estimate_georef
from .georef.fix_geometry import MIN_UP_AGREEMENT
from .georef.gnss import GnssFixes
from .georef.horizontal import horizontal_plane
from .importers import IMPORTERS, detect_format
from .importers import importer_options as importer_options_for
from .importers.base import (
    BuildSummary,
    DepthSamples,
    DepthUnavailable,
    ImportedDataset,
    ImportedFrame,
    MissingDatumError,
    SourceError,
)
from .importers.orient import FrameOrienter
from .importers.posed import attach_posed_depth
from .redact import RedactOptions, Redactor

if TYPE_CHECKING:
    from .depth.densify import DensifySettings

__all__ = ["DEPTH_MODES", "BuildSummary", "MissingDatumError", "SourceError", "build"]

#: Depth modes of :func:`build` (importers may add their own, e.g. KITTI's ``stereo``).
DEPTH_MODES = ("auto", "none", "posed")
#: A rotation further than this from orthonormal is refused; closer ones are re-orthonormalised.
ROTATION_TOLERANCE = 1e-3


def build(source: str | os.PathLike[str], output: str | os.PathLike[str], *,
          datum: Datum | None = None, format: str | None = None,
          jpeg_quality: int = DEFAULT_JPEG_QUALITY, grid_scale: int = DEFAULT_GRID_SCALE,
          min_depth_samples: int = 1, depth_unit_m: float = 0.01, overwrite: bool = False,
          importer_options: Any = None,
          georef: GeorefOptions | None = None, fixes: GnssFixes | None = None,
          depth: str = "auto", posed_depth: DensifySettings | None = None,
          max_side: int | None = None, grey: bool = False, scale: str | None = None,
          camera_id: str | None = None, redact: RedactOptions | None = None,
          progress: Callable[[int, int], None] | None = None) -> BuildSummary:
    """Import ``source`` and write the map ``output``; returns what was read, written, dropped.

    The world frame is, in this order: geo-referenced with GNSS when ``georef`` (a
    :class:`~sfmap_tools.georef.GeorefOptions`) is given, using ``fixes`` or the source's own;
    else ``datum``; else the datum the source states. ``depth`` is ``auto`` (the source's
    own), ``none`` (no depth), or ``posed`` (dense, estimated from neighbouring frames with
    known poses by both passes of :mod:`sfmap_tools.depth.densify`; a sparse source depth such as
    COLMAP's points bounds each frame's depth range and is kept where the sweep finds none,
    any other is ignored). Raises :class:`SourceError` when
    the source cannot be read or yields no usable frame; then nothing is written at ``output``.
    ``max_side`` stores the images with their longer side at most that many pixels
    (intrinsics scaled exactly, see :mod:`sfmap_tools.common.recode`); a source's depth keeps
    the grid its own resolution gives it, while posed depth is estimated from the stored
    pixels on a grid of the stored size (as ``sfmap densify`` of the map would). ``scale``
    (``metric`` or ``unknown``) overrides what the source declares about its unit (a
    monocular SLAM trajectory in TUM rows is not in metres). ``importer_options``: the
    format's ``Options`` (``sfmap_tools.importers.colmap.Options(images=...)``) or a mapping
    of its field names.
    ``camera_id`` names the source's camera (``NAME-<id>`` for each of several), so that maps
    of two sources that call theirs ``cam0`` can be merged. ``redact`` replaces faces and
    licence plates in each image at the source's resolution before it is resized and stored
    (spec REDACT); the map records the pass and each frame's counts.
    """
    if scale not in (None, "metric", "unknown"):
        raise SourceError(f"scale must be metric or unknown, not {scale!r}")
    if depth not in DEPTH_MODES:
        raise SourceError(f"unknown depth mode {depth!r}; use {', '.join(DEPTH_MODES)}")
    source, output = Path(source), Path(output)
    if not source.is_dir():
        raise SourceError(f"{source}: source folder not found")
    name = format or detect_format(source)
    if name not in IMPORTERS:
        raise SourceError(f"unknown format {name!r}; known: {', '.join(IMPORTERS)}")
    dataset: ImportedDataset = IMPORTERS[name].load(source,
                                                    importer_options_for(name, importer_options))
    if camera_id is not None:
        dataset = _renamed_cameras(dataset, camera_id)
    if scale is not None:
        if scale == "unknown" and datum is not None and datum.is_geodetic:
            raise SourceError("a map at a geodetic datum is in metres: --scale unknown needs "
                              "--local")
        dataset = replace(dataset, metric_scale=scale == "metric")
    elif dataset.metric_scale is None:
        unstated = [f"{source}: the source does not state its unit (no 'scale', nor "
                            "depth in metres, GNSS or a geodetic datum): it is taken as unknown "
                            "and distances are reported in map units; give --scale metric (or "
                            "\"scale\": \"metric\" in the layout) if the poses are in metres"]
        dataset = replace(dataset, metric_scale=False,
                          warnings=[*dataset.warnings, *unstated])
    from .common.recode import RecodeOptions, recoded_camera

    summary = BuildSummary(output=str(output), format=name, warnings=list(dataset.warnings))
    for frame_name, reason in dataset.drops:
        summary.frames_read += 1
        summary.drop(frame_name, reason)
    frames: Iterable[ImportedFrame] = _checked(dataset.frames, source)
    if georef is not None:
        frames, datum = _georeference(frames, fixes or dataset.fixes, georef, summary)
    datum = datum or dataset.datum
    if datum is not None and not datum.is_geodetic:  # a local frame: say whether it is metric
        datum = Datum.local("metric" if dataset.metric_scale else "unknown")
    grids = {camera.camera_id: dataset.grid_cameras.get(camera.camera_id)
             or grid_camera(camera, grid_scale) for camera in dataset.cameras}
    orienter = FrameOrienter({c.camera_id: c for c in dataset.cameras}, grids,
                             dataset.grid_cameras, grid_scale)
    default_camera = dataset.cameras[0].camera_id if dataset.cameras else ""
    posed_report: Callable[[], dict[str, Any]] | None = None
    if depth == "none":
        frames = (replace(item, depth_points=None) for item in frames)
    elif depth == "posed":  # frames with unusable poses are no one's neighbour (and dropped)
        items = list(_oriented(frames, orienter, default_camera, summary))
        usable = [item for item in items if _pose_problem(item.T_world_cam) is None]
        # estimated from the stored pixels, on a grid of the stored size (as sfmap densify)
        swept = {c: recoded_camera(camera, RecodeOptions(max_side=max_side))
                 for c, camera in orienter.cameras.items()}
        orienter.grids.update({c: grid_camera(camera, grid_scale)
                               for c, camera in swept.items() if camera != orienter.cameras[c]})
        posed, posed_report = attach_posed_depth(
            usable, swept, orienter.grids, default_camera, posed_depth,
            anchors=dataset.sparse_depth, unit_m=depth_unit_m,
            min_samples=min_depth_samples) if usable else ([], None)
        frames = [*posed, *(item for item in items if _pose_problem(item.T_world_cam))]
    if datum is None:
        raise MissingDatumError(f"{source}: the source states no datum; give an ENU origin "
                                "(--origin), mark the map local (--local) or geo-reference it "
                                "with GNSS fixes (--georef, --gnss, --exif)")
    valid_fractions = []
    provenance = ProvenanceEntry(
        operation="import", time_utc=now_utc(), tool="sfmap build",
        tool_version=_version(), inputs=({"path": str(source), "format": name},),
        parameters={"jpeg_quality": jpeg_quality, "grid_scale": grid_scale,
                    "max_side": max_side, "grey": grey,
                    "min_depth_samples": min_depth_samples, "depth_unit_m": depth_unit_m,
                    "georef": None if georef is None else georef.to_dict(), "depth": depth,
                    "redact": None if redact is None else asdict(redact),
                    **dataset.parameters})
    stored: dict[str, Camera] = {}  # cameras declared as frames use them (a turned one too)
    redactor = None if redact is None else Redactor(redact)
    with MapWriter(output, datum=datum, cameras=[], sessions=[dataset.session],
                   overwrite=overwrite) as writer:
        if redactor is not None:
            writer.add_redaction(redactor.record())
        for info in dataset.descriptor_sets:
            writer.add_descriptor_set(info)
        camera_up, with_pose = np.zeros(3), 0  # summed camera up axes (OpenCV: minus y)
        written: list[NDArray[np.float64]] = []  # poses, for a local map's up axis
        for done, item in enumerate(_oriented(frames, orienter, default_camera, summary),
                                    start=1):
            summary.frames_read += 1
            pose = np.asarray(item.T_world_cam, float)
            if pose.shape == (4, 4) and np.isfinite(pose).all():
                camera_up, with_pose = camera_up - pose[:3, 1], with_pose + 1
            camera_id = item.camera_id or default_camera
            if camera_id not in stored:
                stored[camera_id] = recoded_camera(orienter.cameras[camera_id],
                                                   RecodeOptions(max_side=max_side))
                writer.add_camera(stored[camera_id])
                writer.add_camera(orienter.grids[camera_id])
            fraction = _add_frame(writer, item,
                                  (orienter.cameras[camera_id], stored[camera_id]),
                                  orienter.grids[camera_id], dataset, summary, jpeg_quality,
                                  min_depth_samples, depth_unit_m, grey, redactor)
            if fraction is not None:
                valid_fractions.append(fraction)
            if summary.frames_written > len(written):
                written.append(pose)
            if progress is not None:
                progress(done, dataset.frame_count)
        if summary.frames_written == 0:
            raise SourceError(f"{source}: no frame could be imported "
                               f"({dict(summary.dropped) or 'the source has no frames'})")
        if datum.is_geodetic and georef is None and with_pose:
            _check_enu_claim(camera_up / with_pose, source, summary)
        writer.add_provenance(replace(provenance, result=summary.to_dict()))
    if valid_fractions:
        summary.mean_valid_depth_fraction = float(np.mean(valid_fractions))
    if posed_report is not None:
        summary.posed_depth = posed_report()
    if not datum.is_geodetic:
        summary.up = _local_up(np.stack(written), dataset)
    if orienter.turned:
        summary.warnings.append(
            "photos stored turned (EXIF orientation) are kept as displayed, their camera and "
            "pose turned with them: " + ", ".join(
                f"{count} by {90 * turns} degrees" for turns, count in sorted(
                    orienter.turned.items())))
    return summary


def _local_up(T_world_cam: NDArray[np.float64], dataset: ImportedDataset) -> dict[str, Any]:
    """The up axis of a local map and why: the source's measured gravity when it has one
    (with the cameras' estimate beside it), else what plots, eval and georef estimate."""
    try:
        plane = horizontal_plane(T_world_cam, geodetic=False).to_dict()
    except ValueError as exc:
        plane = {"up": None, "source": str(exc)}
    if dataset.up is None:
        return plane
    return {"up": np.round(dataset.up, 6).tolist(), "source": dataset.up_source,
            "estimated": plane}


def _renamed_cameras(dataset: ImportedDataset, name: str) -> ImportedDataset:
    """``dataset`` with its camera called ``name`` (``name-<id>`` for each of several), its
    frames and depth grids following."""
    cameras = dataset.cameras
    new = {c.camera_id: name if len(cameras) == 1 else f"{name}-{c.camera_id}" for c in cameras}
    try:
        renamed = [replace(c, camera_id=new[c.camera_id]) for c in cameras]
        grids = {new[k]: replace(g, camera_id=f"{new[k]}-depth")
                 for k, g in dataset.grid_cameras.items()}
    except FormatError as exc:
        raise SourceError(f"--camera-id {name!r}: {exc}") from None
    frames = (replace(item, camera_id=new[item.camera_id or cameras[0].camera_id])
              for item in dataset.frames)
    return replace(dataset, cameras=renamed, grid_cameras=grids, frames=frames)


def _oriented(frames: Iterable[ImportedFrame], orienter: FrameOrienter, default_camera: str,
              summary: BuildSummary) -> Iterator[ImportedFrame]:
    """The frames turned to their displayed pixels; those that cannot be are dropped."""
    for item in frames:
        oriented = orienter.orient(item, default_camera)
        if isinstance(oriented, str):
            summary.frames_read += 1
            summary.drop(item.name, oriented)
        else:
            yield oriented


#: A source whose cameras agree on an up axis further than this from the datum's up (ENU z)
#: is warned about: its world frame is probably not ENU.
ENU_UP_WARNING_DEG = 45.0


def _check_enu_claim(mean_up: NDArray[np.float64], source: Path, summary: BuildSummary) -> None:
    """Warn when a map placed at an ENU origin (``--origin``, or a datum the source states)
    has cameras whose agreed up axis is far from ENU up: KITTI's and TUM's world frames are
    not ENU, and such a map would be geo-referenced lying on its side. A warning, not an
    error: nadir (drone) cameras legitimately look down with their up axis horizontal."""
    agreement = float(np.linalg.norm(mean_up))
    if agreement < MIN_UP_AGREEMENT:
        return
    angle = float(np.degrees(np.arccos(np.clip(mean_up[2] / agreement, -1.0, 1.0))))
    if angle > ENU_UP_WARNING_DEG:
        summary.warnings.append(
            f"{source}: the cameras' up axis is {angle:.0f} degrees from the datum's up (ENU "
            "z): the source's world frame does not look like ENU (KITTI's and TUM's are not); "
            "unless the cameras look straight down, rebuild with --local or geo-reference "
            "with GNSS fixes (--gnss)")


def _checked(frames: Iterable[ImportedFrame], source: Path) -> Iterator[ImportedFrame]:
    """The importer's frames; a value it could not convert (a time of ``inf``, a number too
    large) becomes a SourceError naming the source."""
    iterator = iter(frames)
    while True:
        try:
            item = next(iterator)
        except StopIteration:
            return
        except (ValueError, OverflowError) as exc:
            raise SourceError(f"{source}: {exc}") from None
        yield item


def _georeference(frames: Iterable[ImportedFrame], fixes: GnssFixes | None,
                  options: GeorefOptions,
                  summary: BuildSummary) -> tuple[list[ImportedFrame], Datum]:
    """Frames moved into ENU by GNSS geo-referencing (frames with bad poses are dropped first)."""
    if fixes is None:
        raise SourceError("geo-referencing needs GNSS fixes: give a fix file or a source that "
                          "ships them")
    items = []
    for item in frames:
        problem = _pose_problem(item.T_world_cam)
        if problem:
            summary.frames_read += 1
            summary.drop(item.name, problem)
        else:
            items.append(item)
    if not items:
        raise SourceError("no frame has a usable pose to geo-reference")
    poses = np.stack([np.asarray(item.T_world_cam, float) for item in items])
    try:
        # Named fixes (photo EXIF) belong to image files: match them by file stem.
        names = [item.name if item.image_jpeg is not None else Path(item.image_path).stem
                 for item in items]
        result = estimate_georef(poses, np.array([item.timestamp_ns for item in items]), fixes,
                                 names=names, options=options)
    except GeorefError as exc:
        raise SourceError(f"geo-referencing failed: {exc}") from None
    summary.georef = result.to_dict()
    moved = result.apply(poses)
    return [replace(item, T_world_cam=T) for item, T in zip(items, moved)], result.datum


def _pose_problem(T: Any) -> str | None:
    """Why a pose cannot be used, or None."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return "pose is not a finite 4x4 transform"
    if not is_rotation_matrix(T[:3, :3], ROTATION_TOLERANCE):
        return "rotation is not orthonormal"
    return None


def _image(item: ImportedFrame, camera: Camera, summary: BuildSummary
           ) -> tuple[np.ndarray | None, bytes | None]:
    """The frame's RGB pixels, and its JPEG bytes when the source gave them ready; pixels is
    None (and the frame counted as dropped) when the image is unusable."""
    reason = "unreadable image"
    if item.image_jpeg is not None:
        pixels = decode_image_bytes(item.image_jpeg)
        if not item.keep_jpeg or image_header(item.image_jpeg)[2] != 1:  # untagged pixels
            item = replace(item, image_jpeg=None)
    else:
        pixels, reason = read_image(item.image_path)
    if pixels is None:
        summary.drop(item.name, reason)
        return None, None
    if pixels.shape[:2] != (camera.height, camera.width):
        summary.drop(item.name, f"image size differs from camera {camera.width}x{camera.height}")
        return None, None
    if pixels.dtype == np.uint16:
        pixels = (pixels / 257).astype(np.uint8)
    if pixels.ndim == 3:
        pixels = cv2.cvtColor(pixels, cv2.COLOR_BGRA2RGB if pixels.shape[2] == 4
                              else cv2.COLOR_BGR2RGB)
    return pixels, item.image_jpeg


def _version() -> str:
    from sfmap_format import __version__
    return __version__


def _depth_points(item: ImportedFrame) -> tuple[np.ndarray | DepthSamples | GridDepth | None,
                                                DepthUnavailable]:
    """The frame's depth as camera-frame points (or samples with sigmas, or a grid already),
    or None and why it has none."""
    assert item.depth_points is not None
    try:
        points = item.depth_points()
    except DepthUnavailable as exc:
        return None, exc
    return points, DepthUnavailable("depth unreadable")


def _add_frame(writer: MapWriter, item: ImportedFrame, camera_pair: tuple[Camera, Camera],
               grid: Camera, dataset: ImportedDataset, summary: BuildSummary, quality: int,
               min_samples: int, unit: float, grey: bool = False,
               redactor: Redactor | None = None) -> float | None:
    """Encode and write one frame; returns its valid depth fraction (None without depth).
    ``camera_pair``: the source's camera and the one the image is stored with; ``grey``
    stores the image in grey; ``redactor`` replaces faces and plates first."""
    source_camera, camera = camera_pair
    problem = _pose_problem(item.T_world_cam)
    if problem:
        summary.drop(item.name, problem)
        return None
    T = np.asarray(item.T_world_cam, dtype=np.float64)
    pixels, jpeg = _image(item, source_camera, summary)
    if pixels is None:
        return None
    redacted: dict[str, int] = {}
    if redactor is not None:
        pixels, redacted = redactor.redact(pixels)
        summary.regions_redacted.update(redacted)
        if any(redacted.values()):
            jpeg = None  # the source's bytes show what was redacted
    if camera != source_camera:
        pixels, jpeg = cv2.resize(pixels, (camera.width, camera.height),
                                  interpolation=cv2.INTER_AREA), None
    if grey and pixels.ndim == 3:
        pixels, jpeg = cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY), None
    depth_png, sigma_png, fraction = None, None, None
    if item.depth_points is not None:
        points, why = _depth_points(item)
        sigma = None
        if points is None:
            summary.no_depth(why.reason, why.subject or item.name)
        else:
            if isinstance(points, GridDepth):  # --depth posed: on this grid already
                z, sigma = points.depth, points.sigma
            elif isinstance(points, DepthSamples):
                z, sigma = points.to_grid(grid, min_samples)
            else:
                z = points_to_grid(points, grid, min_samples)
            counts = depth_to_counts(z, unit)
            fraction = float((counts > 0).mean())
            if fraction == 0.0:
                summary.no_depth("no valid depth cell", item.name)
            else:
                depth_png = encode_depth_png(counts)
                if sigma is not None:
                    sigma_png = encode_sigma_png(np.where(counts > 0, sigma_to_counts(sigma), 0
                                                          ).astype(np.uint8))
    else:
        summary.no_depth("source has no depth", item.name)
    t, q = pose_parts(T)
    writer.add_frame(
        Frame(frame_id=item.name, session_id=dataset.session.session_id,
              camera_id=camera.camera_id, timestamp_ns=item.timestamp_ns,
              time_system=dataset.time_system, t_world_cam=t, q_world_cam=q,
              image_quality=-1 if jpeg else quality, redaction=redacted,
              depth_camera_id=grid.camera_id if depth_png else None,
              depth_unit_m=unit if depth_png else None),
        image=jpeg or encode_jpeg(pixels, quality), depth=depth_png, depth_sigma=sigma_png,
        descriptors=item.descriptors or None)
    summary.frames_written += 1
    summary.frames_with_depth += depth_png is not None
    return fraction if depth_png else None
