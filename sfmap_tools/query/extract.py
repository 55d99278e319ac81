"""Extract one frame's JPEG and a viewable depth picture from a map."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import SfMap, TargetExistsError
from sfmap_format.codecs import image_codec, image_size
from sfmap_format.writer import write_atomically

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


def extract_frame(sfmap: SfMap, frame: int | str, out_dir: Path,
                  overwrite: bool = False) -> list[Path]:
    """Write ``<id>.jpg`` (the stored bytes; ``.webp`` or ``.avif`` for images stored in those
    codecs), ``<id>_depth.png`` (a picture, at image size)
    and ``<id>_depth16.png`` (the stored 16-bit grid) into ``out_dir``; returns the paths.

    Each file is written atomically; existing files are refused unless ``overwrite``.
    """
    index = sfmap.index_of(frame)
    record = sfmap.frame(index)
    image = sfmap.image_bytes(index)
    suffix = {"webp": ".webp", "avif": ".avif"}.get(image_codec(image) or "", ".jpg")
    outputs = {out_dir / f"{record.frame_id}{suffix}": image}
    depth = sfmap.depth(index)
    if depth is not None:
        try:  # at the stored image's own size: a damaged manifest may state another
            size: tuple[int, int] | None = image_size(image)[1:]
        except (ValueError, OSError):  # not an image, or beyond the decoder's pixel budget
            size = None
        ok, picture = cv2.imencode(".png", depth_visualisation(depth.metres, size))
        if not ok:
            raise RuntimeError("OpenCV could not encode the depth picture")
        outputs[out_dir / f"{record.frame_id}_depth.png"] = picture.tobytes()
        outputs[out_dir / f"{record.frame_id}_depth16.png"] = sfmap.depth_bytes(index)
    existing = [str(p) for p in outputs if p.exists()]
    if existing and not overwrite:
        raise TargetExistsError(f"would replace {', '.join(existing)}; pass overwrite",
                                path=str(out_dir))
    out_dir.mkdir(parents=True, exist_ok=True)
    return [write_atomically(path, data, overwrite=True) for path, data in outputs.items()]
