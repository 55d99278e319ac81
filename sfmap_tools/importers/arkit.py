"""What the iPhone LiDAR capture apps (Record3D, Stray Scanner) share: ARKit's world, whose +Y
axis is up (gravity-aligned when the session starts) and whose unit is the metre, and LiDAR
depth with a per-cell confidence (ARKit's low 0, medium 1, high 2)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import Camera

from ..depth.grids import backproject_depth_image
from .base import DepthUnavailable

__all__ = ["ARKIT_UP", "ARKIT_UP_SOURCE", "DEFAULT_MIN_CONFIDENCE", "confident_points"]

#: Up in ARKit's world frame (``ARConfiguration.WorldAlignment.gravity``).
ARKIT_UP = np.array([0.0, 1.0, 0.0])
ARKIT_UP_SOURCE = "ARKit's gravity-aligned world (+Y up)"
#: Depth cells below this ARKit confidence are invalid (0 = low: edges, far or dark surfaces).
DEFAULT_MIN_CONFIDENCE = 1


def confident_points(depth_m: NDArray[np.floating], camera: Camera, confidence: Path | None,
                     min_confidence: int) -> NDArray[np.float64]:
    """The 3-D points of a metric depth image seen through ``camera`` (scaled to the depth
    size), cells whose confidence map (8-bit PNG of 0 / 1 / 2, the depth's size) says less
    than ``min_confidence`` left out; without a confidence file every finite cell counts."""
    depth = np.array(depth_m, np.float64)
    if confidence is not None:
        levels = cv2.imread(str(confidence), cv2.IMREAD_UNCHANGED)
        if levels is None or levels.ndim != 2:
            raise DepthUnavailable("confidence map unreadable", confidence.name)
        if levels.shape != depth.shape:
            raise DepthUnavailable(f"confidence map of another size than its depth "
                                   f"({levels.shape[1]}x{levels.shape[0]}, "
                                   f"{depth.shape[1]}x{depth.shape[0]})", confidence.name)
        depth[levels < min_confidence] = np.nan
    depth[~(depth > 0)] = np.nan
    return backproject_depth_image(depth, camera)
