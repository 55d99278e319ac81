"""``sfmap export --to colmap`` (issue 28): a model pycolmap reads, whose points reproject onto
their observations by pycolmap's own projection, and that the COLMAP importer reads back
into the same poses and intrinsics (and the same pixels, re-encoded)."""

from __future__ import annotations

import functools
import json
import shutil

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Camera, Datum, Frame, MapWriter, Session, open_map
from sfmap_format.codecs import depth_to_counts, encode_depth_png, encode_jpeg
from sfmap_format.pose import pose_parts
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


#: The scene of the undistortion test: a smooth texture as a pinhole camera (focal 100 px,
#: centre of a canvas three times the images' size) sees it.
CANVAS_FOCAL, CANVAS_SIZE = 100.0, (480, 360)


def _canvas(camera: Camera, pinhole_rays: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """The texture sampled along rays ``(x / z, y / z)`` (H, W, 2), as ``camera`` shows it."""
    centre = (np.array(CANVAS_SIZE) - 1) / 2
    maps = (pinhole_rays * CANVAS_FOCAL + centre).astype(np.float32)
    return cv2.remap(texture, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)


def _pixel_rays(camera: Camera) -> np.ndarray:
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64),
                       np.arange(camera.height, dtype=np.float64))
    rays = camera.normalised_rays(np.column_stack([u.ravel(), v.ravel()]))
    return rays.reshape(camera.height, camera.width, 2)


@pytest.mark.parametrize("camera", [
    Camera(camera_id="fish", model="OPENCV_FISHEYE", width=160, height=120,
           params=(90.0, 90.0, 79.5, 59.5, 0.08, -0.02, 0.004, 0.0)),
    Camera(camera_id="phone", model="FULL_OPENCV", width=160, height=90,  # Meshroom's iPhone
           params=(140.9, 140.9, 80.0, 45.0, 0.2667, -2.0577, 0.0, 0.0, 5.4594, 0.0, 0.0,
                   0.0))])
def test_undistorted_export_shows_through_pinholes_what_the_cameras_saw(tmp_path, camera):
    rng = np.random.default_rng(3)
    texture = cv2.resize(rng.integers(60, 200, (45, 60, 3)).astype(np.uint8), CANVAS_SIZE,
                         interpolation=cv2.INTER_CUBIC)
    seen = _canvas(camera, _pixel_rays(camera), texture)
    grid = Camera.pinhole("g", 16, 12, 9.0, 9.0, 7.5, 5.5)
    path = tmp_path / "distorted.sfmap.h5"
    with MapWriter(path, datum=Datum.local("metric"), cameras=[camera, grid],
                   sessions=[Session(session_id="s0")]) as writer:
        for i in range(3):
            T = np.eye(4)
            T[0, 3] = 0.2 * i
            t, q = pose_parts(T)
            writer.add_frame(Frame(frame_id=f"f{i}", session_id="s0", camera_id=camera.camera_id,
                                   timestamp_ns=10**18 + i * 10**8, t_world_cam=t,
                                   q_world_cam=q, depth_camera_id="g", depth_unit_m=0.01),
                             image=encode_jpeg(seen, 98),
                             depth=encode_depth_png(depth_to_counts(np.full((12, 16), 8.0))))
    out = tmp_path / "colmap"
    done = runner.invoke(app, ["export", str(path), "--to", "colmap", "--undistort", "-o",
                               str(out), "--json"])
    assert done.exit_code == 0, done.output
    assert json.loads(done.stdout)["undistorted"] == 1
    model = pycolmap.Reconstruction(str(out))
    exported = model.cameras[1]
    assert exported.model_name == "PINHOLE" and (exported.width, exported.height) == (
        camera.width, camera.height)
    fx, fy, cx, cy = exported.params
    pinhole = Camera.pinhole("p", camera.width, camera.height, fx, fy, cx - 0.5, cy - 0.5)
    grey = functools.partial(cv2.cvtColor, code=cv2.COLOR_RGB2GRAY)  # JPEG halves colour
    expected = grey(_canvas(pinhole, _pixel_rays(pinhole), texture)).astype(float)
    for image in model.images.values():
        undistorted = cv2.imread(str(out / "images" / image.name), cv2.IMREAD_GRAYSCALE)
        error = np.abs(undistorted - expected).mean()
        assert error < 2.0  # JPEG twice, two resamplings
        assert error < 0.3 * np.abs(grey(seen) - expected).mean()  # the images as stored
        assert undistorted.min() > 40  # no blank pixel: the view lies inside the camera's
        for point2d in image.points2D:  # the points' observations are the pinholes'
            xyz = model.points3D[point2d.point3D_id].xyz
            assert np.allclose(image.project_point(xyz), point2d.xy, atol=1e-6)
    # the view is the widest without a blank pixel: 2 % wider leaves the camera's image
    wider = Camera.pinhole("w", camera.width, camera.height, fx / 1.02, fy / 1.02, cx - 0.5,
                           cy - 0.5)
    corners = np.array([[0.0, 0.0], [camera.width - 1.0, 0.0], [0.0, camera.height - 1.0],
                        [camera.width - 1.0, camera.height - 1.0]])
    edges = np.concatenate([corners, [[camera.width / 2, 0.0], [0.0, camera.height / 2]]])
    rays = wider.normalised_rays(edges)
    pixels, ok = camera.project(np.column_stack([rays, np.ones(len(rays))]))
    outside = ~ok | (pixels < -0.5).any(axis=1) | (pixels[:, 0] > camera.width - 0.5) \
        | (pixels[:, 1] > camera.height - 0.5)
    assert outside.any()


def test_undistort_leaves_pinhole_cameras_and_their_images_as_they_are(street, tmp_path):
    plain = export_colmap(street, tmp_path / "plain")
    undistorted = export_colmap(street, tmp_path / "undistorted", undistort=True)
    assert undistorted.undistorted == 0 and undistorted.points == plain.points
    for image in sorted((tmp_path / "plain" / "images").iterdir()):
        assert (tmp_path / "undistorted" / "images" / image.name).read_bytes() \
            == image.read_bytes()
    assert (tmp_path / "undistorted" / "cameras.txt").read_text() \
        == (tmp_path / "plain" / "cameras.txt").read_text()
