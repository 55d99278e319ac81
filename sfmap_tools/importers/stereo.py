"""Depth from a rectified stereo pair with OpenCV semi-global matching and a left-right check."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["stereo_depth"]


def _matcher(num_disparities: int, block: int) -> cv2.StereoSGBM:
    return cv2.StereoSGBM.create(minDisparity=0, numDisparities=num_disparities, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block,
                                 disp12MaxDiff=-1, uniquenessRatio=10, speckleWindowSize=100,
                                 speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def stereo_depth(left: NDArray[np.uint8], right: NDArray[np.uint8], fx: float, baseline_m: float,
                 num_disparities: int = 128, block: int = 5, max_lr_diff: float = 1.0,
                 min_disparity: float = 1.0) -> NDArray[np.float64]:
    """z-depth (metres, NaN invalid) of the left image of a rectified greyscale pair.

    A pixel is kept when its left and right disparities agree within ``max_lr_diff`` pixels
    (the right disparity is computed on the mirrored pair) and its disparity exceeds
    ``min_disparity``.
    """
    if left.shape != right.shape:
        raise ValueError(f"stereo images differ in size: {left.shape} vs {right.shape}")
    if baseline_m <= 0 or fx <= 0:
        raise ValueError("stereo needs a positive focal length and baseline")
    matcher = _matcher(num_disparities, block)
    disparity_left = matcher.compute(left, right).astype(np.float64) / 16.0
    disparity_right = matcher.compute(right[:, ::-1].copy(), left[:, ::-1].copy())
    disparity_right = disparity_right[:, ::-1].astype(np.float64) / 16.0
    h, w = disparity_left.shape
    u = np.arange(w)[None, :].repeat(h, axis=0)
    target = np.rint(u - disparity_left).astype(np.int64)
    inside = (target >= 0) & (target < w) & (disparity_left > min_disparity)
    rows = np.arange(h)[:, None].repeat(w, axis=1)
    matched = np.zeros_like(disparity_left)
    matched[inside] = disparity_right[rows[inside], target[inside]]
    consistent = inside & (np.abs(matched - disparity_left) <= max_lr_diff)
    depth = np.full(disparity_left.shape, np.nan)
    depth[consistent] = fx * baseline_m / disparity_left[consistent]
    return depth
