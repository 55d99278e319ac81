"""Depth for monocular frames with known poses (``sfmap build --depth posed``):
:func:`attach_posed_depth` gives every imported frame dense depth from both passes of
:mod:`sfmap_tools.depth.densify`, as ``sfmap densify`` gives a map's frames: the plane sweep
(whose depth range the sparse tracker of :mod:`sfmap_tools.depth.tracks` bounds where the
source has no 3-D points), then the cells still empty filled from the neighbours'."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera
from sfmap_format.codecs import DEFAULT_DEPTH_UNIT_M

from ..common.imageio import decode_image_bytes, read_image
from ..depth.grids import points_to_grid
from .base import ImportedFrame

__all__ = ["attach_posed_depth"]

if TYPE_CHECKING:
    from ..depth.densify import DensifySettings


def _gray(path: Path | None, jpeg: bytes | None, camera: Camera) -> NDArray[np.uint8] | None:
    """The frame's grey pixels at ``camera``'s size (a map stores them smaller, --max-side)."""
    gray = (decode_image_bytes(jpeg, cv2.IMREAD_GRAYSCALE) if jpeg is not None
            else read_image(path, cv2.IMREAD_GRAYSCALE)[0])
    if gray is None or gray.shape == (camera.height, camera.width):
        return gray
    return cv2.resize(gray, (camera.width, camera.height), interpolation=cv2.INTER_AREA)


def attach_posed_depth(items: list[ImportedFrame], cameras: dict[str, Camera],
                       grids: dict[str, Camera], default_camera: str,
                       settings: DensifySettings | None = None, anchors: bool = False,
                       unit_m: float = DEFAULT_DEPTH_UNIT_M, min_samples: int = 1
                       ) -> tuple[list[ImportedFrame], Callable[[], dict[str, Any]]]:
    """The frames (in time order) with dense depth grids from their posed neighbours
    (:class:`sfmap_tools.depth.densify.TwoPassDepth`), their images read at the size of
    their camera in ``cameras``, their depth in ``unit_m`` metres per count, a
    cell of the sweep kept with at least ``min_samples`` pixels. ``anchors``: the frames' own
    depth is sparse SfM points, used to bound each frame's depth range (and kept where the
    sweep finds none). A frame is swept when it or a neighbour is first asked for. Also
    returns what the depth was made with, once the frames' depth has been read: the frames'
    spacing (:func:`sfmap_tools.depth.densify.frame_spacing`), the confirming neighbours
    asked for, and the shares of the cells the second pass filled and grew."""
    from ..depth.densify import (
        DenseDepth,
        DensifySettings,
        FramePoses,
        TwoPassDepth,
        frame_spacing,
        settings_for,
    )

    ordered = sorted(items, key=lambda item: item.timestamp_ns)
    ids = [item.camera_id or default_camera for item in ordered]
    poses = FramePoses(T_world_cam=np.stack([np.asarray(item.T_world_cam, np.float64)
                                             for item in ordered]),
                       cameras=[cameras[c] for c in ids])

    def gray(i: int) -> NDArray[np.uint8] | None:
        return _gray(ordered[i].image_path, ordered[i].image_jpeg, poses.cameras[i])

    def anchor_points(i: int) -> NDArray[np.float64] | None:
        loader = ordered[i].depth_points
        found = None if loader is None else loader()
        return found if isinstance(found, np.ndarray) else None

    def own_depth(i: int) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """The source's sparse points on the grid (kept where the sweep finds nothing)."""
        grid = grids[ids[i]]
        empty = np.full((grid.height, grid.width), np.nan)
        points = anchor_points(i) if anchors else None
        return (empty if points is None else points_to_grid(points, grid)), empty, unit_m

    settings = settings or DensifySettings()
    spacing = frame_spacing(poses, settings)
    settings = settings_for(spacing, settings)
    frame_grids = [grids[c] for c in ids]
    dense = DenseDepth(poses, gray, frame_grids, anchor_points if anchors else None, settings)
    passes = TwoPassDepth(dense, frame_grids, own_depth, min_samples)

    def report() -> dict[str, Any]:
        return {**asdict(spacing), "min_confirming": settings.min_confirming,
                "filled_fraction": passes.filled_fraction,
                "grown_fraction": passes.grown_fraction}

    return [replace(item, depth_points=functools.partial(passes.grid_depth, i))
            for i, item in enumerate(ordered)], report
