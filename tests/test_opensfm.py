"""OpenSfM ``reconstruction.json`` (issue 28): the real berlin reconstruction imports to the
poses and camera that kapture's own converter made of it, geo-referenced by its
reference_lla; camera models map by OpenSfM's projection formulas; unsupported ones are
refused per camera, counted."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sfmap_format import Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.importers import detect_format
from sfmap_tools.importers.opensfm import sfmap_camera

from .conftest import SHARED_DATA

BERLIN = SHARED_DATA / "kapture_samples" / "berlin"


@pytest.mark.skipif(not (BERLIN / "opensfm").is_dir(), reason=f"{BERLIN}: sample absent")
def test_berlin_imports_as_kaptures_converter_read_it(tmp_path):
    assert detect_format(BERLIN / "opensfm") == "opensfm"
    summary = build(BERLIN / "opensfm", tmp_path / "o.sfmap.h5")  # datum: reference_lla
    assert summary.frames_written == 3 and summary.frames_with_depth == 3
    build(BERLIN / "kapture", tmp_path / "k.sfmap.h5", datum=Datum.local())
    reference = json.loads((BERLIN / "opensfm" / "reference_lla.json").read_text())
    with open_map(tmp_path / "o.sfmap.h5") as osfm, open_map(tmp_path / "k.sfmap.h5") as kap:
        assert osfm.datum.origin == (reference["latitude"], reference["longitude"],
                                     reference["altitude"])
        assert list(osfm.frames.frame_id) == list(kap.frames.frame_id)
        assert np.abs(osfm.frames.T_world_cam - kap.frames.T_world_cam).max() < 1e-9
        ours = osfm.cameras[str(osfm.frames.camera_id[0])]
        theirs = kap.cameras[str(kap.frames.camera_id[0])]
        assert (ours.model, ours.params) == (theirs.model, theirs.params)


@pytest.mark.skipif(not (BERLIN / "opensfm").is_dir(), reason=f"{BERLIN}: sample absent")
def test_without_tracks_each_shot_takes_the_points_it_sees(tmp_path):
    source = tmp_path / "osfm"
    shutil.copytree(BERLIN / "opensfm", source,
                    ignore=shutil.ignore_patterns("tracks.csv", "features", "matches"))
    summary = build(source, tmp_path / "untracked.sfmap.h5")
    assert summary.frames_with_depth == 3
    assert any("no tracks.csv" in w for w in summary.warnings)
    build(BERLIN / "opensfm", tmp_path / "tracked.sfmap.h5")
    with open_map(tmp_path / "untracked.sfmap.h5") as seen, \
            open_map(tmp_path / "tracked.sfmap.h5") as observed:
        for i in range(3):
            a, b = seen.depth(i), observed.depth(i)
            both = a.valid & b.valid
            # the cells of the points a shot observed come back, at the same depth
            assert both.sum() > 0.8 * b.valid.sum()
            assert np.median(np.abs(a.metres[both] / b.metres[both] - 1)) < 0.01


def _opensfm_pixel(camera: dict, point: np.ndarray) -> np.ndarray:
    """OpenSfM's own projection (its formulas), in sfmap pixels."""
    w, h = camera["width"], camera["height"]
    size = max(w, h)
    x, y = point[0] / point[2], point[1] / point[2]
    if camera["projection_type"] == "brown":
        r2 = x * x + y * y
        radial = 1 + camera["k1"] * r2 + camera["k2"] * r2 ** 2 + camera["k3"] * r2 ** 3
        xd = x * radial + 2 * camera["p1"] * x * y + camera["p2"] * (r2 + 2 * x * x)
        yd = y * radial + 2 * camera["p2"] * x * y + camera["p1"] * (r2 + 2 * y * y)
        u, v = camera["focal_x"] * xd + camera["c_x"], camera["focal_y"] * yd + camera["c_y"]
    else:  # fisheye
        r = np.hypot(x, y)
        theta = np.arctan(r)
        d = theta * (1 + camera["k1"] * theta ** 2 + camera["k2"] * theta ** 4)
        u, v = camera["focal"] * d * x / r, camera["focal"] * d * y / r
    # normalised -> pixels, pixel centres at integers
    return np.array([u * size + w / 2 - 0.5, v * size + h / 2 - 0.5])


def test_camera_models_follow_opensfms_formulas():
    brown = {"projection_type": "brown", "width": 640, "height": 480, "focal_x": 0.9,
             "focal_y": 0.88, "c_x": 0.01, "c_y": -0.02, "k1": 0.1, "k2": -0.02, "k3": 0.003,
             "p1": 0.001, "p2": -0.002}
    fisheye = {"projection_type": "fisheye", "width": 640, "height": 480, "focal": 0.5,
               "k1": 0.05, "k2": -0.01}
    point = np.array([0.3, -0.2, 1.5])
    for values in (brown, fisheye):
        camera = sfmap_camera("c", values, "c")
        pixels, ok = camera.project(point[None])
        assert ok[0] and np.allclose(pixels[0], _opensfm_pixel(values, point), atol=1e-9)


def test_unsupported_cameras_drop_their_shots_with_a_counted_reason(tmp_path):
    if not (BERLIN / "opensfm").is_dir():
        pytest.skip(f"{BERLIN}: sample absent")
    source = tmp_path / "osfm"
    shutil.copytree(BERLIN / "opensfm" / "images", source / "images")
    data = json.loads((BERLIN / "opensfm" / "reconstruction.json").read_text())
    shots = data[0]["shots"]
    data[0]["cameras"]["pano"] = {"projection_type": "spherical", "width": 3264,
                                  "height": 1632}
    shots["03.jpg"]["camera"] = "pano"
    (source / "reconstruction.json").write_text(json.dumps(data))
    summary = build(source, tmp_path / "s.sfmap.h5", datum=Datum.local())
    assert summary.frames_written == 2
    assert any("spherical" in reason for reason in summary.dropped)
    assert sum(summary.dropped.values()) == 1
