"""PnP on the correspondences real matching produces: duplicated SIFT locations, degenerate
samples. ``tests/data/pnp/duplicate_sift_points.npz`` is the input (26 correspondences, 19
distinct world points) on which OpenCV's SQPnP RANSAC raised an assertion error inside
``Localizer.localize`` during the synthetic-street benchmark."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sfmap_format import Camera
from sfmap_tools.localize.geometry import solve_pnp

DATA = Path(__file__).parent / "data" / "pnp"
CAMERA = Camera.pinhole("cam", 512, 384, 358.4, 358.4, 255.5, 191.5)


def test_the_input_that_crashed_sqpnp_gives_no_pose_instead_of_an_exception():
    data = np.load(DATA / "duplicate_sift_points.npz")
    np.testing.assert_allclose(data["K"], CAMERA.K)
    result = solve_pnp(data["world"], data["pixels"], CAMERA, min_inliers=15)
    assert result.T_world_cam is None and len(result.inliers) == 0


def test_duplicated_correspondences_still_solve_with_indices_into_the_input():
    rng = np.random.default_rng(0)
    world = rng.uniform([-5, -3, 8], [5, 3, 20], (60, 3))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.05, -0.2, 0.02]))[0]
    T[:3, 3] = [0.5, -0.2, 1.0]
    camera_points = (world - T[:3, 3]) @ T[:3, :3]  # R^T (x - t)
    pixels = (camera_points[:, :2] / camera_points[:, 2:] * 358.4 + [255.5, 191.5]).astype(
        np.float32)
    repeated = np.r_[np.arange(60), np.arange(0, 60, 3)]  # every third point twice
    result = solve_pnp(world[repeated], pixels[repeated], CAMERA, min_inliers=15)
    assert result.T_world_cam is not None
    np.testing.assert_allclose(result.T_world_cam, T, atol=1e-4)
    assert result.inliers.max() < len(repeated)
    assert len(np.unique(repeated[result.inliers])) == len(result.inliers)  # each point once
