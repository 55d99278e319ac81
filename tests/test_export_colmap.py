"""``sfmap export --to colmap`` (issue 28): a model pycolmap reads, whose points reproject onto
their observations by pycolmap's own projection, and that the COLMAP importer reads back
into the same poses and intrinsics (and the same pixels, re-encoded)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Camera, Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.cli.app import app
from sfmap_tools.common.errors import ToolUsageError
from sfmap_tools.exporters import export_colmap
from sfmap_tools.exporters.colmap import colmap_camera_params

from .tiling_helpers import write_street_map

pycolmap = pytest.importorskip("pycolmap", reason="the check reads with COLMAP's own reader "
                                                  "(pip install -e '.[dev]')")
runner = CliRunner()


@pytest.fixture
def street(tmp_path):
    """Ten frames driving east, 1.5 m apart, looking north at a wall 15 m away (depth on all
    but one)."""
    points = np.stack([np.arange(10.0) * 1.5, np.zeros(10)], 1)
    return write_street_map(tmp_path / "street.sfmap.h5", points, np.ones(10, int),
                            without_depth=frozenset({4}))


@pytest.mark.parametrize("binary", [False, True])
def test_pycolmap_reads_the_export_and_its_points_reproject(street, tmp_path, binary):
    out = tmp_path / "colmap"
    report = export_colmap(street, out, binary=binary, voxel=0.25)
    model = pycolmap.Reconstruction(str(out))
    assert (model.num_images(), model.num_cameras()) == (10, 1)
    assert model.num_points3D() == report.points > 100
    with open_map(street) as sfmap:
        camera = sfmap.cameras["cam"]
        exported = model.cameras[1]
        assert exported.model_name == camera.model
        assert np.allclose(exported.params, colmap_camera_params(camera), atol=0, rtol=0)
        for image in model.images.values():
            row = int(np.flatnonzero(sfmap.frames.frame_id == image.name.split(".")[0])[0])
            # the pose: camera centre and axes of the map frame
            T = sfmap.frame(row).T_world_cam
            assert np.allclose(image.projection_center(), T[:3, 3], atol=1e-9)
            world_from_cam = image.cam_from_world().inverse().matrix()
            assert np.allclose(world_from_cam[:3, :3], T[:3, :3], atol=1e-9)
            # every observation: pycolmap's projection of its point lands on it
            for point2d in image.points2D:
                if not point2d.has_point3D():
                    continue
                xyz = model.points3D[point2d.point3D_id].xyz
                projected = exported.img_from_cam(image.cam_from_world() * xyz)
                assert np.linalg.norm(projected - point2d.xy) < 0.5
            assert (out / "images" / image.name).read_bytes() == sfmap.image_bytes(row)
    tracks = [len(p.track.elements) for p in model.points3D.values()]
    assert max(tracks) >= 3  # the wall is seen from several frames
    assert all(model.images[k].num_points3D == 0 for k in model.images
               if model.images[k].name.startswith("f00004"))  # the frame without depth
    assert report.not_carried["descriptor sets"] == 1
    assert report.not_carried["frames without depth (registered, no points)"] == 1


def test_the_export_imports_back_to_the_same_poses_intrinsics_and_images(street, tmp_path):
    out = tmp_path / "colmap"
    export_colmap(street, out)
    back = tmp_path / "back.sfmap.h5"
    build(out, back, datum=Datum.local("metric"), format="colmap")
    with open_map(street) as a, open_map(back) as b:
        assert len(b) == len(a)
        for i in range(len(a)):
            j = int(np.flatnonzero(b.frames.frame_id == a.frames.frame_id[i])[0])
            assert np.abs(b.frame(j).T_world_cam - a.frame(i).T_world_cam).max() < 1e-9
            # build re-encodes what it imports (which drops the source's metadata): the
            # pixels agree to JPEG's loss at the same quality, not byte for byte
            difference = np.abs(b.image(j).astype(int) - a.image(i).astype(int))
            assert difference.mean() < 8
        camera_a, camera_b = a.cameras["cam"], next(iter(b.cameras.values()))
        assert camera_b.model == camera_a.model
        assert np.allclose(camera_b.params, camera_a.params, atol=1e-12, rtol=0)


def test_distorted_cameras_keep_their_model_and_parameters(tmp_path):
    """A fisheye and an OpenCV camera export with COLMAP's parameter order, +0.5 px."""
    for camera in (Camera(camera_id="f", model="OPENCV_FISHEYE", width=64, height=48,
                          params=(40.0, 41.0, 31.5, 23.5, 0.1, -0.02, 0.003, 0.0)),
                   Camera(camera_id="o", model="OPENCV", width=64, height=48,
                          params=(40.0, 41.0, 31.5, 23.5, 0.1, -0.02, 0.001, 0.002))):
        colmap = pycolmap.Camera(model=camera.model, width=64, height=48,
                                 params=colmap_camera_params(camera))
        ray = np.array([0.1, -0.05, 1.0])
        ours, ok = camera.project(ray[None])
        assert ok[0]
        assert np.allclose(colmap.img_from_cam(ray), ours[0] + 0.5, atol=1e-9)


def test_cli_export_reports_what_it_could_not_carry_and_refuses_to_clobber(street, tmp_path):
    out = tmp_path / "colmap"
    done = runner.invoke(app, ["export", str(street), "--to", "colmap", "-o", str(out),
                               "--json"])
    assert done.exit_code == 0, done.output
    report = json.loads(done.stdout)
    assert report["format"] == "colmap" and report["images"] == 10
    assert report["not_carried"]["descriptor sets"] == 1
    again = runner.invoke(app, ["export", str(street), "--to", "colmap", "-o", str(out)])
    assert again.exit_code == 2 and "exists" in again.output
    replaced = runner.invoke(app, ["export", str(street), "--to", "colmap", "-o", str(out),
                                   "--overwrite", "--binary"])
    assert replaced.exit_code == 0, replaced.output
    assert (out / "cameras.bin").exists() and not (out / "cameras.txt").exists()
    other = tmp_path / "somebody-elses"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ToolUsageError, match="not a COLMAP export"):
        export_colmap(street, other, overwrite=True)
    assert (other / "notes.txt").read_text() == "keep me"
    geo = runner.invoke(app, ["export", str(street), "--to", "geojson", "-o",
                              str(tmp_path / "f.geojson")])
    assert geo.exit_code == 0 and "10 frames" in geo.output
    shutil.rmtree(out)
    missing = runner.invoke(app, ["export", str(street)])
    assert missing.exit_code == 2
    misplaced = runner.invoke(app, ["export", str(street), "--to", "kapture", "-o",
                                    str(tmp_path / "k"), "--binary"])
    assert misplaced.exit_code == 2 and "an option of --to colmap" in misplaced.output
    misplaced = runner.invoke(app, ["export", str(street), "--to", "geojson", "-o",
                                    str(tmp_path / "g.geojson"), "--voxel", "0.5"])
    assert misplaced.exit_code == 2 and "--to colmap, kapture and nerfstudio" in misplaced.output
