"""Depth for monocular frames with known poses (``sfmap build --depth posed``):
:func:`attach_posed_depth` gives every imported frame dense depth from the plane sweep of
:mod:`sfmap_tools.depth.densify` (whose depth range the sparse tracker of
:mod:`sfmap_tools.depth.tracks` bounds where the source has no 3-D points)."""

from __future__ import annotations

import functools
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

from ..common.imageio import decode_image_bytes, read_image
from .base import ImportedFrame

__all__ = ["attach_posed_depth"]

if TYPE_CHECKING:
    from ..depth.densify import DensifySettings


def _gray(path: Path | None, jpeg: bytes | None) -> NDArray[np.uint8] | None:
    if jpeg is not None:
        return decode_image_bytes(jpeg, cv2.IMREAD_GRAYSCALE)
    return read_image(path, cv2.IMREAD_GRAYSCALE)[0]


def attach_posed_depth(items: list[ImportedFrame], cameras: dict[str, Camera],
                       grids: dict[str, Camera], default_camera: str,
                       settings: DensifySettings | None = None, anchors: bool = False
                       ) -> list[ImportedFrame]:
    """The frames (in time order) with dense depth from their posed neighbours
    (:class:`sfmap_tools.depth.densify.DenseDepth`). ``anchors``: the frames' own depth is sparse
    SfM points, used to bound each frame's depth range."""
    from ..depth.densify import DenseDepth, DensifySettings, FramePoses, frame_spacing, settings_for

    ordered = sorted(items, key=lambda item: item.timestamp_ns)
    ids = [item.camera_id or default_camera for item in ordered]
    poses = FramePoses(T_world_cam=np.stack([np.asarray(item.T_world_cam, np.float64)
                                             for item in ordered]),
                       cameras=[cameras[c] for c in ids])

    def gray(i: int) -> NDArray[np.uint8] | None:
        return _gray(ordered[i].image_path, ordered[i].image_jpeg)

    def anchor_points(i: int) -> NDArray[np.float64] | None:
        loader = ordered[i].depth_points
        found = None if loader is None else loader()
        return found if isinstance(found, np.ndarray) else None

    settings = settings or DensifySettings()
    settings = settings_for(frame_spacing(poses, settings), settings)
    dense = DenseDepth(poses, gray, [grids[c] for c in ids],
                       anchor_points if anchors else None, settings)
    return [replace(item, depth_points=functools.partial(dense.estimate, i))
            for i, item in enumerate(ordered)]
