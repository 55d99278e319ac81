"""Extract one frame's JPEG and a viewable depth picture from a map."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import SfMap

__all__ = ["depth_visualisation", "extract_frame"]


def depth_visualisation(depth_m: NDArray[np.float32], size: tuple[int, int] | None = None,
                        ) -> NDArray[np.uint8]:
    """A colour (BGR) picture of a depth grid: near is warm, invalid cells are black.

    Colours use log depth between the 2nd and 98th percentile of the valid cells; ``size``
    (width, height) enlarges the grid with nearest-neighbour so cells stay visible.
    """
    valid = np.isfinite(depth_m)
    picture = np.zeros(depth_m.shape + (3,), np.uint8)
    if valid.any():
        log_depth = np.log(depth_m[valid])
        lo, hi = np.percentile(log_depth, [2, 98])
        scaled = np.clip((log_depth - lo) / max(hi - lo, 1e-6), 0, 1)
        grey = np.zeros(depth_m.shape, np.uint8)
        grey[valid] = (255 * (1 - scaled)).astype(np.uint8)
        picture = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
        picture[~valid] = 0
    if size is not None:
        picture = cv2.resize(picture, size, interpolation=cv2.INTER_NEAREST)
    return picture


def extract_frame(sfmap: SfMap, frame: int | str, out_dir: Path) -> list[Path]:
    """Write ``<id>.jpg`` (the stored bytes), ``<id>_depth.png`` (a picture, at image size)
    and ``<id>_depth16.png`` (the stored 16-bit grid) into ``out_dir``; returns the paths."""
    index = sfmap.index_of(frame)
    record = sfmap.frame(index)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [out_dir / f"{record.frame_id}.jpg"]
    written[0].write_bytes(sfmap.image_bytes(index))
    depth = sfmap.depth(index)
    if depth is not None:
        camera = sfmap.cameras[record.camera_id]
        picture_path = out_dir / f"{record.frame_id}_depth.png"
        cv2.imwrite(str(picture_path),
                    depth_visualisation(depth.metres, (camera.width, camera.height)))
        raw_path = out_dir / f"{record.frame_id}_depth16.png"
        raw_path.write_bytes(sfmap.depth_bytes(index))
        written += [picture_path, raw_path]
    return written
