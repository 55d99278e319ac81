"""``sfmap recode``: store a map's images smaller, in grey, in another codec or quality.

Images are the bulk of a map (about 80 % of its bytes). Recoding resizes each camera's images
so that their longer side is at most ``max_side`` (or their width ``width``), never up,
with area interpolation; the camera's intrinsics are scaled with the pixel-centre convention
(:meth:`sfmap_format.Camera.resized`; distortion coefficients act on normalised coordinates and
stay). Depth grids keep their own cameras and bytes, as do depth sigmas, descriptor sets,
extensions and every other field: only the image blobs, their camera sizes and the frames'
``image_quality`` change. An image that needs no change is copied byte for byte. ``codec``
converts images to JPEG, WebP or AVIF (spec IMG-1, IMG-4); ``--codec jpeg`` turns a map of
another codec back into one every reader decodes.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera, FormatError, Frame, SfMap, open_map
from sfmap_format.codecs import (
    DEFAULT_IMAGE_QUALITY,
    IMAGE_CODECS,
    ImageSizeError,
    decode_image,
    depth_to_counts,
    encode_depth_png,
    encode_image,
    encode_sigma_png,
    image_codec,
    sigma_to_counts,
)
from sfmap_format.convert import DepthBlobs, copy_frames, refuse_same_file, writer_like

from ..redact import RedactOptions, Redactor
from .provenance import derived_from

__all__ = ["ImageRecoder", "RecodeOptions", "RecodeSummary", "recode_map", "recoded_camera"]


#: The ``for_devices`` setting of each codec, (longest side, quality): the smallest of the
#: storage curve whose localization stays within 0.98 of the full-resolution map's on every
#: measured map (the synthetic street, KITTI 06 and 07; RESULTS "Storage curve").
DEVICE_SETTINGS: dict[str, tuple[int, int]] = {"jpeg": (512, 40), "webp": (512, 60),
                                               "avif": (512, 40)}


@dataclass(frozen=True)
class RecodeOptions:
    """What to change; None keeps it. ``quality`` is the quality of re-encoded images in their
    codec (default :data:`~sfmap_format.codecs.DEFAULT_IMAGE_QUALITY` of the codec when only
    the size, colour or codec changes); ``codec`` the codec they are stored in (default each
    image's own)."""

    max_side: int | None = None
    width: int | None = None
    quality: int | None = None
    grey: bool = False
    codec: str | None = None
    #: Requantise depth grids to this unit (metres per count; coarser units compress better).
    depth_unit_m: float | None = None
    #: Merge depth cells in blocks of this many a side (a grid 1/factor^2 the size; see
    #: :func:`coarser_depth`).
    depth_factor: int | None = None
    #: Replace faces and licence plates before encoding (spec REDACT; see
    #: :mod:`sfmap_tools.redact`): every image is decoded, redacted and re-encoded.
    redact: RedactOptions | None = None

    def __post_init__(self) -> None:
        if self.max_side is not None and self.width is not None:
            raise ValueError("give either max_side or width, not both")
        for name in ("max_side", "width"):
            value = getattr(self, name)
            if value is not None and value < 16:
                raise ValueError(f"{name} {value} is below 16 pixels")
        if self.quality is not None and not 1 <= self.quality <= 100:
            raise ValueError(f"image quality {self.quality} is not 1..100")
        if self.codec is not None and self.codec not in IMAGE_CODECS:
            raise ValueError(f"image codec {self.codec!r} is not one of "
                             f"{', '.join(IMAGE_CODECS)}")
        if self.grey and self.codec == "webp":
            raise ValueError("WebP has no greyscale mode (grey images would be stored as "
                             "RGB); store grey images as jpeg or avif")
        if self.depth_unit_m is not None and not 0 < self.depth_unit_m <= 1.0:
            raise ValueError(f"depth unit {self.depth_unit_m} m is not in (0, 1]")
        if self.depth_factor is not None and not 2 <= self.depth_factor <= 16:
            raise ValueError(f"depth factor {self.depth_factor} is not 2..16")

    @property
    def changes_depth(self) -> bool:
        return self.depth_unit_m is not None or self.depth_factor is not None

    @classmethod
    def for_devices(cls, codec: str = "jpeg") -> RecodeOptions:
        """The storage curve's setting for maps shipped to devices in ``codec``
        (:data:`DEVICE_SETTINGS`; JPEG: longest side 512 px, quality 40)."""
        return cls(codec=codec).with_device_defaults()

    def with_device_defaults(self) -> RecodeOptions:
        """These options with the size, quality and codec they leave open taken from
        :data:`DEVICE_SETTINGS` (of their codec, JPEG when none is given)."""
        codec = self.codec or "jpeg"
        side, quality = DEVICE_SETTINGS[codec]
        sized = self.max_side is not None or self.width is not None
        return replace(self, codec=codec, quality=self.quality or quality,
                       max_side=self.max_side if sized else side)


def recoded_camera(camera: Camera, options: RecodeOptions) -> Camera:
    """``camera`` for its images after recoding (itself when their size does not change)."""
    if options.width is not None:
        scale = options.width / camera.width
    elif options.max_side is not None:
        scale = options.max_side / max(camera.width, camera.height)
    else:
        return camera
    if scale >= 1:
        return camera  # never up
    width = max(round(camera.width * scale), 1)
    height = max(round(camera.height * scale), 1)
    return camera.resized(width, height)


@dataclass
class RecodeSummary:
    output: str
    frames: int = 0
    images_recoded: int = 0
    image_bytes_before: int = 0
    image_bytes_after: int = 0
    depth_bytes_before: int = 0
    depth_bytes_after: int = 0
    cameras: dict[str, str] = field(default_factory=dict)  # id: "WxH -> WxH"
    #: Regions replaced per redaction class (empty without --redact).
    regions_redacted: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class ImageRecoder:
    """Recodes the images of frames as ``options`` say: the cameras to declare, and each
    frame with its new image quality, redaction counts and image bytes (the same object when
    nothing changes). Cameras not in ``image_cameras`` (depth grids) are kept. A redacted
    image keeps its own quality unless ``options`` set one, and is redacted at its stored
    size, before any resizing; its counts add to those of earlier passes."""

    def __init__(self, cameras: Iterable[Camera], image_cameras: set[str],
                 options: RecodeOptions) -> None:
        self.options = options
        self._before = {c.camera_id: c for c in cameras}
        self._after = {k: recoded_camera(c, options) if k in image_cameras else c
                       for k, c in self._before.items()}
        self._image_cameras = image_cameras
        self._reencode = options.grey or options.quality is not None
        self._redactor = None if options.redact is None else Redactor(options.redact)
        #: The record of the pass these options make, for the written map's manifest.
        self.redaction = None if self._redactor is None else self._redactor.record()
        #: Regions replaced so far, per class.
        self.regions_redacted: dict[str, int] = dict.fromkeys(
            options.redact.classes if options.redact else (), 0)

    @property
    def cameras(self) -> list[Camera]:
        return list(self._after.values())

    def changed_sizes(self) -> dict[str, str]:
        """``{camera id: "WxH -> WxH"}`` of the image cameras."""
        return {k: f"{self._before[k].width}x{self._before[k].height} -> {c.width}x{c.height}"
                for k, c in self._after.items() if k in self._image_cameras}

    def recode(self, frame: Frame, data: bytes, source: str | os.PathLike[str] | None = None
               ) -> tuple[Frame, bytes]:
        """``frame`` and its image bytes after recoding (both unchanged when nothing is to
        change for it); ``source``, the map they come from, is named in errors."""
        source_codec = image_codec(data) or "jpeg"  # an unknown stream fails to decode below
        codec = self.options.codec or source_codec
        resize = self._after[frame.camera_id] != self._before[frame.camera_id]
        if not (resize or self._reencode or codec != source_codec or self._redactor):
            return frame, data
        before = self._before[frame.camera_id]
        try:
            pixels = decode_image(data, size=(before.width, before.height))
        except ValueError as exc:
            raise FormatError(f"image cannot be decoded: {exc}",
                              requirement="IMG-2" if isinstance(exc, ImageSizeError) else "IMG-1",
                              location=f"frames[{frame.frame_id}].image",
                              path=None if source is None else str(source)) from None
        quality = self.options.quality or DEFAULT_IMAGE_QUALITY[codec]
        if self._redactor is not None:
            pixels, counts = self._redactor.redact(pixels)
            for name, count in counts.items():
                self.regions_redacted[name] += count
            frame = replace(frame, redaction={**frame.redaction, **{
                k: frame.redaction.get(k, 0) + v for k, v in counts.items()}})
            if not (resize or self._reencode or codec != source_codec):
                if not any(counts.values()):
                    return frame, data  # nothing found: the stored bytes stay
                quality = frame.image_quality if 1 <= frame.image_quality <= 100 else quality
        if resize:
            camera = self._after[frame.camera_id]
            pixels = cv2.resize(pixels, (camera.width, camera.height),
                                interpolation=cv2.INTER_AREA)
        if self.options.grey and pixels.ndim == 3:
            pixels = cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY)
        return (replace(frame, image_quality=quality),
                encode_image(np.ascontiguousarray(pixels), codec, quality))


#: Cells of a merged depth block may differ from their median by this share at most; a
#: block that straddles a depth edge becomes invalid instead of getting a depth in between.
BLOCK_DEPTH_TOLERANCE = 0.05


def coarser_depth(counts: NDArray[np.uint16], sigma: NDArray[np.float32] | None, factor: int
                  ) -> tuple[NDArray[np.uint16], NDArray[np.float32] | None]:
    """A depth grid (and its relative sigmas) merged in ``factor x factor`` blocks (the right
    and bottom cells that do not fill a block are dropped): a block keeps the median of its
    valid cells when at least half are valid and they agree within
    ``BLOCK_DEPTH_TOLERANCE``, else it is invalid; its sigma is the largest of those cells'."""
    rows, cols = counts.shape[0] // factor, counts.shape[1] // factor

    def blocks(grid: NDArray[np.generic]) -> NDArray[np.float64]:
        cut = np.asarray(grid[:rows * factor, :cols * factor], np.float64)
        return cut.reshape(rows, factor, cols, factor).transpose(0, 2, 1, 3).reshape(
            rows, cols, factor * factor)

    depth = blocks(counts)
    depth[depth == 0] = np.nan
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN blocks: invalid below
        median = np.nanmedian(depth, axis=2)
        spread = np.nanmax(np.abs(depth - median[..., None]), axis=2)
        keep = (np.isfinite(depth).sum(axis=2) * 2 >= factor * factor) \
            & (spread <= BLOCK_DEPTH_TOLERANCE * median)
        merged = np.where(keep, np.rint(median), 0).astype(np.uint16)
        if sigma is None:
            return merged, None
        worst = np.nanmax(np.where(np.isfinite(depth), blocks(sigma), np.nan), axis=2)
    return merged, np.where(keep, worst, np.nan).astype(np.float32)


def coarser_camera(camera: Camera, factor: int) -> Camera:
    """The depth camera of a grid merged by :func:`coarser_depth`."""
    width, height = camera.width // factor * factor, camera.height // factor * factor
    return replace(camera, width=width, height=height).resized(width // factor,
                                                               height // factor)


def _recoded_depth(sfmap: SfMap, i: int, options: RecodeOptions
                   ) -> tuple[bytes, bytes | None]:
    """Frame ``i``'s depth and sigma PNGs in ``options``' unit and grid; cells that became
    invalid (merged across an edge, or nearer than half a unit) lose their sigma (DEPTH-5)."""
    grid = sfmap.depth(i)
    assert grid is not None
    counts, sigma = grid.counts, sfmap.depth_sigma(i)
    if options.depth_factor is not None:
        counts, sigma = coarser_depth(counts, sigma, options.depth_factor)
    if options.depth_unit_m is not None:
        counts = depth_to_counts(counts * grid.unit_m, options.depth_unit_m)
    if sigma is None:
        return encode_depth_png(counts), None
    return encode_depth_png(counts), encode_sigma_png(sigma_to_counts(
        np.where(counts > 0, sigma, np.nan)))


def recode_map(source: str | os.PathLike[str], output: str | os.PathLike[str],
               options: RecodeOptions, *, overwrite: bool = False,
               progress: Callable[[int], None] | None = None) -> RecodeSummary:
    """Write ``output``: ``source`` with its images recoded as ``options`` say."""
    started = time.perf_counter()
    source, output = Path(source), Path(output)
    refuse_same_file(source, output)
    summary = RecodeSummary(output=str(output))
    with open_map(source) as sfmap:
        images = ImageRecoder(sfmap.manifest.cameras, set(sfmap.frames.camera_id.tolist()),
                              options)
        summary.cameras = images.changed_sizes()

        def image(i: int, frame: Frame, data: bytes) -> tuple[Frame, bytes]:
            frame, recoded = images.recode(frame, data, sfmap.path)
            summary.image_bytes_before += len(data)
            summary.image_bytes_after += len(recoded)
            summary.images_recoded += recoded is not data
            return frame, recoded

        def depth(i: int, frame: Frame) -> DepthBlobs:
            png, sigma = sfmap.depth_bytes(i) or None, sfmap.depth_sigma_bytes(i) or None
            summary.depth_bytes_before += len(png or b"")
            if png is not None and options.changes_depth:
                png, sigma = _recoded_depth(sfmap, i, options)
                frame = replace(frame, depth_unit_m=options.depth_unit_m or frame.depth_unit_m)
            summary.depth_bytes_after += len(png or b"")
            return frame, png, sigma

        cameras = images.cameras
        if options.depth_factor is not None:
            grids = {str(c) for c in set(sfmap.frames.depth_camera_id) if c}
            if grids & set(sfmap.frames.camera_id.tolist()):
                raise ValueError(f"{source}: a camera serves both images and depth grids; "
                                 "--depth-factor needs separate depth cameras")
            cameras = [coarser_camera(c, options.depth_factor) if c.camera_id in grids else c
                       for c in cameras]
        with writer_like(sfmap, output, overwrite=overwrite, keep_identity=False,
                         cameras=cameras) as writer:
            if images.redaction is not None:
                writer.add_redaction(images.redaction)
            summary.frames = copy_frames(sfmap, writer, progress=progress, image=image,
                                         depth=depth)
            summary.regions_redacted = dict(images.regions_redacted)
            summary.seconds = time.perf_counter() - started
            writer.add_provenance(derived_from(
                "recode", source, sfmap, asdict(options),
                {k: v for k, v in summary.to_dict().items() if k != "output"}))
    return summary
