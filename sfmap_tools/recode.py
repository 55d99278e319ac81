"""``sfmap recode``: store a map's images smaller, in grey or at another JPEG quality.

Images are the bulk of a map (about 80 % of its bytes). Recoding resizes each camera's images
so that their longer side is at most ``max_side`` (or their width ``width``), never up,
with area interpolation; the camera's intrinsics are scaled with the pixel-centre convention
(:meth:`sfmap_format.Camera.resized`; distortion coefficients act on normalised coordinates and
stay). Depth grids keep their own cameras and bytes, as do depth sigmas, descriptor sets,
extensions and every other field: only the image blobs, their camera sizes and the frames'
``image_quality`` change. An image that needs no change is copied byte for byte.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sfmap_format import Camera, Frame, open_map
from sfmap_format.codecs import DEFAULT_JPEG_QUALITY, decode_jpeg, encode_jpeg
from sfmap_format.convert import copy_frames, refuse_same_file, writer_like

from .provenance import derived_from

__all__ = ["RecodeOptions", "RecodeSummary", "recode_map", "recoded_camera"]


#: The ``for_devices`` setting, chosen from the storage curve.
DEVICE_MAX_SIDE = 512
DEVICE_QUALITY = 40


@dataclass(frozen=True)
class RecodeOptions:
    """What to change; None keeps it. ``quality`` is the JPEG quality of re-encoded images
    (default the spec's recommended 60 when only the size or colour changes)."""

    max_side: int | None = None
    width: int | None = None
    quality: int | None = None
    grey: bool = False

    def __post_init__(self) -> None:
        if self.max_side is not None and self.width is not None:
            raise ValueError("give either max_side or width, not both")
        for name in ("max_side", "width"):
            value = getattr(self, name)
            if value is not None and value < 16:
                raise ValueError(f"{name} {value} is below 16 pixels")
        if self.quality is not None and not 1 <= self.quality <= 100:
            raise ValueError(f"JPEG quality {self.quality} is not 1..100")

    @classmethod
    def for_devices(cls) -> RecodeOptions:
        """The smallest setting of the storage curve (RESULTS "Storage curve") whose
        localization stays within 0.98 of the full-resolution map's on every measured map
        (the synthetic street, KITTI 06 and 07): longest side 512 px, JPEG quality 40."""
        return cls(max_side=DEVICE_MAX_SIDE, quality=DEVICE_QUALITY)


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
    cameras: dict[str, str] = field(default_factory=dict)  # id: "WxH -> WxH"
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def recode_map(source: str | os.PathLike[str], output: str | os.PathLike[str],
               options: RecodeOptions, *, overwrite: bool = False,
               progress: Callable[[int], None] | None = None) -> RecodeSummary:
    """Write ``output``: ``source`` with its images recoded as ``options`` say."""
    started = time.perf_counter()
    source, output = Path(source), Path(output)
    refuse_same_file(source, output)
    summary = RecodeSummary(output=str(output))
    with open_map(source) as sfmap:
        image_cameras = set(sfmap.frames.camera_id.tolist())
        cameras = {c.camera_id: recoded_camera(c, options) if c.camera_id in image_cameras
                   else c for c in sfmap.manifest.cameras}
        summary.cameras = {k: f"{sfmap.cameras[k].width}x{sfmap.cameras[k].height} -> "
                              f"{c.width}x{c.height}" for k, c in cameras.items()
                           if k in image_cameras}
        changes = options.grey or options.quality is not None
        quality = options.quality or DEFAULT_JPEG_QUALITY

        def image(i: int, jpeg: bytes) -> bytes:
            summary.image_bytes_before += len(jpeg)
            camera = cameras[str(sfmap.frames.camera_id[i])]
            resize = camera != sfmap.cameras[camera.camera_id]
            if not resize and not changes:
                summary.image_bytes_after += len(jpeg)
                return jpeg
            pixels = decode_jpeg(jpeg)
            if resize:
                pixels = cv2.resize(pixels, (camera.width, camera.height),
                                    interpolation=cv2.INTER_AREA)
            if options.grey and pixels.ndim == 3:
                pixels = cv2.cvtColor(pixels, cv2.COLOR_RGB2GRAY)
            data = encode_jpeg(np.ascontiguousarray(pixels), quality)
            summary.images_recoded += 1
            summary.image_bytes_after += len(data)
            return data

        def edit(i: int, frame: Frame) -> Frame:
            camera = cameras[frame.camera_id]
            same = camera == sfmap.cameras[frame.camera_id] and not changes
            return frame if same else replace(frame, image_quality=quality)

        with writer_like(sfmap, output, overwrite=overwrite, keep_identity=False,
                         cameras=list(cameras.values())) as writer:
            summary.frames = copy_frames(sfmap, writer, progress=progress, edit=edit,
                                         image=image)
            summary.seconds = time.perf_counter() - started
            writer.add_provenance(derived_from(
                "recode", source, sfmap, asdict(options),
                {k: v for k, v in summary.to_dict().items() if k != "output"}))
    return summary
