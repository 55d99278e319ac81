"""Data sfmap did not make: each case here once gave a wrong result with exit 0 (issue 11)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import open_map
from sfmap_tools.cli.app import app

from .conftest import shared_data

runner = CliRunner()


def _colmap_two_cameras(root: Path) -> Path:
    """A binary COLMAP model (written by pycolmap) whose first camera is a fisheye sfmap
    stores and whose second is a model it does not (EQUIRECTANGULAR)."""
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap (dev extra) not installed")
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model="SIMPLE_RADIAL_FISHEYE", width=64, height=48, params=[40.0, 32.0, 24.0, 0.01],
        camera_id=1))
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model="EQUIRECTANGULAR", width=64, height=32, params=[32.0, 16.0], camera_id=2))
    images = root / "images"
    images.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for image_id in range(1, 5):
        camera_id = 1 if image_id <= 3 else 2
        name = f"{image_id:03d}.png"
        size = (48, 64) if camera_id == 1 else (32, 64)
        cv2.imwrite(str(images / name), rng.integers(0, 255, (*size, 3), dtype=np.uint8))
        image = pycolmap.Image(name=name, camera_id=camera_id, image_id=image_id)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, 0.0, 0.0, 1.0])),
                                np.array([-0.5 * image_id, 0.0, 0.0]))
        rec.add_image_with_trivial_frame(image, pose)
    model = root / "sparse"
    model.mkdir()
    rec.write_binary(str(model))
    return root


def test_one_unsupported_colmap_camera_drops_only_its_frames(tmp_path: Path):
    source = _colmap_two_cameras(tmp_path / "colmap")
    out = tmp_path / "m.sfmap.h5"
    result = runner.invoke(app, ["build", str(source), "-o", str(out), "--local", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["frames_written"] == 3
    (reason, count), = summary["dropped"].items()
    assert count == 1 and "EQUIRECTANGULAR" in reason
    with open_map(out) as m:
        assert [c.model for c in m.manifest.cameras if not c.camera_id.endswith("depth")] == [
            "SIMPLE_RADIAL_FISHEYE"]


def test_real_t265_fisheye_rig_imports_with_its_model(tmp_path: Path):
    source = shared_data("kapture_samples", "t265", "ros_kapture")
    out = tmp_path / "t265.sfmap.h5"
    result = runner.invoke(app, ["build", str(source), "-o", str(out), "--local", "--json"])
    assert result.exit_code == 0, result.output
    with open_map(out) as m:
        models = {c.camera_id: c.model for c in m.manifest.cameras}
        assert models["cam001"] == models["cam002"] == "OPENCV_FISHEYE"
        assert len(m.frames) == 6
