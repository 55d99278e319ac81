"""Every camera model of the spec projects and unprojects consistently, and as its reference
(OpenCV's fisheye functions, pycolmap) does; a real fisheye rig unprojects to the right angle."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sfmap_format import Camera
from sfmap_format.model import CAMERA_MODELS
from sfmap_tools.depth.grids import backproject_depth, pixel_rays

from .conftest import shared_data

#: One realistic camera per model (848 x 800, T265-like for the fisheyes), and the largest
#: angle off axis the table tests there (perspective models stay below 90 degrees).
CASES = {
    "SIMPLE_PINHOLE": ((300.0, 423.5, 399.5), 55),
    "PINHOLE": ((300.0, 310.0, 420.0, 395.0), 55),
    "SIMPLE_RADIAL": ((300.0, 423.5, 399.5, -0.05), 50),
    "RADIAL": ((300.0, 423.5, 399.5, -0.05, 0.01), 50),
    "OPENCV": ((300.0, 310.0, 420.0, 395.0, -0.1, 0.02, 0.001, -0.002), 45),
    "FULL_OPENCV": ((300.0, 310.0, 420.0, 395.0, -0.1, 0.02, 0.001, -0.002, 0.001, 0.01,
                     0.002, 0.0005), 45),
    "FOV": ((280.0, 281.0, 424.0, 394.0, 0.9), 70),
    "OPENCV_FISHEYE": ((284.468, 285.51, 424.355, 393.742, 0.0008, 0.031, -0.03, 0.005), 100),
    "SIMPLE_RADIAL_FISHEYE": ((285.0, 424.0, 394.0, 0.02), 100),
    "RADIAL_FISHEYE": ((285.0, 424.0, 394.0, 0.02, -0.003), 100),
    "THIN_PRISM_FISHEYE": ((284.0, 285.0, 424.0, 394.0, 0.001, 0.03, 0.0005, -0.0004, -0.03,
                            0.005, 0.0003, -0.0002), 100),
}


def test_the_table_covers_every_model_of_the_spec():
    assert set(CASES) == set(CAMERA_MODELS)


def _directions(max_angle_deg: float, count: int = 400) -> np.ndarray:
    rng = np.random.default_rng(7)
    theta = np.radians(rng.uniform(0, max_angle_deg, count))
    phi = rng.uniform(0, 2 * np.pi, count)
    return np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                            np.cos(theta)])


@pytest.mark.parametrize("model", sorted(CASES))
def test_project_unproject_round_trip(model: str):
    params, max_angle = CASES[model]
    camera = Camera(camera_id="c", model=model, width=848, height=800, params=params)
    rays = _directions(max_angle)
    pixels, valid = camera.project(rays * 3.7)  # any depth: projection is per ray
    assert valid.all()
    back, ok = camera.unproject(pixels)
    assert ok.all()
    np.testing.assert_allclose(back, rays, atol=1e-8)
    again, _ = camera.project(back)
    np.testing.assert_allclose(again, pixels, atol=1e-6)


@pytest.mark.parametrize("model", sorted(m for m in CASES if "FISHEYE" not in m))
def test_perspective_models_refuse_points_behind(model: str):
    params, _ = CASES[model]
    camera = Camera(camera_id="c", model=model, width=848, height=800, params=params)
    _, valid = camera.project(np.array([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0]]))
    assert not valid.any()


def test_opencv_fisheye_agrees_with_cv2_fisheye():
    params, _ = CASES["OPENCV_FISHEYE"]
    camera = Camera(camera_id="c", model="OPENCV_FISHEYE", width=848, height=800,
                    params=params)
    rays = _directions(85)
    ours, _ = camera.project(rays)
    K, D = camera.K, np.array(params[4:8])
    theirs, _ = cv2.fisheye.projectPoints(rays[:, None, :], np.zeros(3), np.zeros(3), K, D)
    np.testing.assert_allclose(ours, theirs.reshape(-1, 2), atol=1e-6)


@pytest.mark.parametrize("model", sorted(CASES))
def test_projection_agrees_with_pycolmap(model: str):
    pycolmap = pytest.importorskip("pycolmap")
    params, max_angle = CASES[model]
    camera = Camera(camera_id="c", model=model, width=848, height=800, params=params)
    rays = _directions(min(max_angle, 85))
    ours, _ = camera.project(rays)
    # COLMAP's pixel centres are at +0.5: shift the principal point and the answer.
    single = model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE",
                       "RADIAL_FISHEYE")
    shifted = list(params)
    c = 1 if single else 2
    shifted[c] += 0.5
    shifted[c + 1] += 0.5
    reference = pycolmap.Camera(model=model, width=848, height=800, params=shifted)
    theirs = np.asarray(reference.img_from_cam(rays)) - 0.5
    np.testing.assert_allclose(ours, theirs, atol=1e-6)


def test_real_t265_fisheye_pixel_unprojects_at_its_true_angle():
    sensors = shared_data("kapture_samples", "t265", "kapture", "sensors", "sensors.txt")
    fields = next(line.split(",") for line in sensors.read_text().splitlines()
                  if line and not line.startswith("#"))
    width, height = int(fields[4]), int(fields[5])
    params = tuple(float(v) for v in fields[6:14])
    camera = Camera(camera_id="t265", model=fields[3].strip(), width=width, height=height,
                    params=params)
    # A pixel whose ray is 65 degrees off axis, by OpenCV's fisheye model.
    ray = np.array([[np.sin(np.radians(65)), 0.0, np.cos(np.radians(65))]])
    pixel, _ = cv2.fisheye.projectPoints(ray[:, None, :], np.zeros(3), np.zeros(3), camera.K,
                                         np.array(params[4:]))
    back, ok = camera.unproject(pixel.reshape(-1, 2))
    assert ok.all() and 0 <= pixel[0, 0, 0] < width
    angle = np.degrees(np.arccos(back[0, 2]))
    assert angle == pytest.approx(65.0, abs=1e-6)  # radial-tangential gave 48 degrees
    x, y = pixel_rays(pixel.reshape(-1, 2), camera)[0]
    assert np.degrees(np.arctan(np.hypot(x, y))) == pytest.approx(65.0, abs=1e-6)


def test_fisheye_depth_backprojection_uses_the_model():
    params, _ = CASES["OPENCV_FISHEYE"]
    camera = Camera(camera_id="c", model="OPENCV_FISHEYE", width=848, height=800,
                    params=params)
    depth = np.full((800, 848), 2.0)
    points = backproject_depth(depth, camera)
    # Every point lies at z = 2 on the ray of its pixel: reprojection gives the pixel back.
    assert np.allclose(points[:, 2], 2.0)
    pixels, valid = camera.project(points)
    v, u = np.nonzero(depth > 0)
    forward = np.isfinite(pixel_rays(np.column_stack([u, v]), camera)).all(1)
    np.testing.assert_allclose(pixels[valid], np.column_stack([u, v])[forward][valid],
                               atol=1e-6)
