"""COLMAP and kapture importers: conventions, real 7-Scenes data, cross-checks against pycolmap
and the kapture package (the formats' own readers)."""

import json
import os
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Datum, open_map, validate
from sfmap_format.pose import invert_pose, matrix_to_quat_wxyz, pose_matrix, quat_wxyz_to_xyzw
from sfmap_tools.build import SourceError, build
from sfmap_tools.cli.app import app
from sfmap_tools.importers import kapture
from sfmap_tools.importers.colmap_model import find_model, read_model

from .conftest import shared_data

runner = CliRunner()
pycolmap = pytest.importorskip("pycolmap", reason="pycolmap (dev extra) not installed")
STAIRS = ("7scenes_stairs",)


def _stairs_frames(sequence: str = "seq-02") -> list[tuple[Path, np.ndarray, np.ndarray]]:
    """(colour image, T_world_cam from 7-Scenes pose.txt, depth in metres) per frame."""
    root = shared_data(*STAIRS, "microsoft", "stairs", sequence)
    out = []
    for pose in sorted(root.glob("*.pose.txt")):
        stem = pose.name.replace(".pose.txt", "")
        depth = cv2.imread(str(root / f"{stem}.depth.png"), cv2.IMREAD_UNCHANGED).astype(float)
        depth[depth == 65535] = 0
        T = np.loadtxt(pose)
        u, _, vt = np.linalg.svd(T[:3, :3])  # 7-Scenes rotations are orthonormal to ~1e-4 only
        T[:3, :3] = u @ vt
        out.append((root / f"{stem}.color.jpg", T, depth / 1000.0))
    return out


def _reconstruction(frames, points_per_frame: int = 400, seed: int = 0):
    """A pycolmap reconstruction of real frames: their poses, and 3-D points lifted from their
    depth (an SfM-like sparse model with one observation per point)."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=640, height=480, params=[585.0, 320.0, 240.0], camera_id=1))
    expected = {}
    for image_id, (path, T_world_cam, depth) in enumerate(frames, start=1):
        v, u = np.nonzero(depth > 0)
        pick = rng.choice(len(u), points_per_frame, replace=False)
        u, v = u[pick], v[pick]
        z = depth[v, u]
        cam = np.column_stack([(u - 319.5) / 585 * z, (v - 239.5) / 585 * z, z])
        world = cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        T_cam_world = invert_pose(T_world_cam)
        q = quat_wxyz_to_xyzw(matrix_to_quat_wxyz(T_cam_world[:3, :3]))
        name = f"{path.parent.name}/{path.name}"
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id,
                               points2D=[pycolmap.Point2D(np.array([a + 0.5, b + 0.5]))
                                         for a, b in zip(u, v)])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(q),
                                                                 T_cam_world[:3, 3]))
        for k, xyz in enumerate(world):
            pid = rec.add_point3D(xyz, pycolmap.Track(), np.zeros(3, np.uint8))
            rec.add_observation(pid, pycolmap.TrackElement(image_id, k))
        expected[name] = (T_world_cam, z)
    return rec, expected


@pytest.mark.parametrize("encoding", ["binary", "text"])
def test_colmap_real_7scenes_model_round_trips_poses_and_sparse_depth(tmp_path, encoding):
    frames = _stairs_frames()
    rec, expected = _reconstruction(frames)
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    getattr(rec, f"write_{encoding}")(str(model))
    images = frames[0][0].parent.parent
    summary = build(tmp_path, tmp_path / "m.sfmap.h5", datum=Datum.local(),
                    importer_options={"images": images})
    assert summary.format == "colmap" and summary.frames_written == 3
    assert summary.frames_with_depth == 3
    assert validate(tmp_path / "m.sfmap.h5").valid
    with open_map(tmp_path / "m.sfmap.h5") as m:
        camera = m.cameras["cam1"]
        assert camera.principal_point == (319.5, 239.5)  # COLMAP's 320 is a half-pixel shift
        for i in range(3):
            frame = m.frame(i)
            name = "seq-02/" + frame.frame_id.removeprefix("seq-02-") + ".jpg"
            T_expected, z = expected[name]
            np.testing.assert_allclose(frame.T_world_cam, T_expected, atol=1e-9)
            grid = m.depth(i).metres
            # The sparse grid holds the lifted points' depth: its medians span the same range.
            assert np.nanmin(grid) >= z.min() - 0.01 and np.nanmax(grid) <= z.max() + 0.01
            assert 0.05 < np.isfinite(grid).mean() < 0.9


def test_colmap_reader_agrees_with_pycolmap(tmp_path):
    rec, _ = _reconstruction(_stairs_frames(), points_per_frame=50)
    rec.write_binary(str(tmp_path))
    ours = read_model(*find_model(tmp_path))
    theirs = pycolmap.Reconstruction(str(tmp_path))
    assert len(ours.images) == theirs.num_images() and len(ours.point_ids) == theirs.num_points3D()
    for image in ours.images:
        reference = theirs.image(image.image_id)
        assert reference.name == image.name
        matrix = reference.cam_from_world().matrix()
        np.testing.assert_allclose(matrix[:, 3], image.t_cam_world, atol=1e-12)
        observed = sorted(p.point3D_id for p in reference.points2D if p.has_point3D())
        assert observed == sorted(image.point3d_ids.tolist())
    for pid in ours.point_ids[:20]:
        np.testing.assert_allclose(ours.points(np.array([pid]))[0], theirs.point3D(pid).xyz)


def test_colmap_truncated_binary_is_a_clear_error(tmp_path):
    rec, _ = _reconstruction(_stairs_frames(), points_per_frame=10)
    rec.write_binary(str(tmp_path))
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(SourceError, match="images.bin: (truncated|count .* exceeds the file)"):
        read_model(tmp_path, ".bin")
    (tmp_path / "images.bin").write_bytes(struct.pack("<Q", 10**12))
    with pytest.raises(SourceError, match="exceeds the file"):
        read_model(tmp_path, ".bin")


def _kapture_with_depth(tmp_path: Path) -> Path:
    """The 7-Scenes kapture sample with its records_data restored: the colour images, and the
    depth maps as kapture stores them (raw float32 metres), made from the original PNGs."""
    source = shared_data(*STAIRS, "kapture", "stairs", "mapping")
    microsoft = shared_data(*STAIRS, "microsoft", "stairs")
    root = tmp_path / "mapping"
    shutil.copytree(source, root)
    data = root / "sensors" / "records_data"
    for sequence in ("seq-02", "seq-03"):
        (data / sequence).mkdir(parents=True)
        for image in (microsoft / sequence).glob("*.color.jpg"):
            os.symlink(image.resolve(), data / sequence / image.name)
        for png in (microsoft / sequence).glob("*.depth.png"):
            depth = cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(np.float32)
            depth[depth == 65535] = 0
            (depth / 1000).astype("<f4").tofile(data / sequence / png.name.removesuffix(".png"))
    return root


def test_kapture_real_7scenes_matches_the_kapture_package_and_7scenes_poses(tmp_path):
    kapture_csv = pytest.importorskip("kapture.io.csv", reason="kapture (dev extra) missing")
    root = _kapture_with_depth(tmp_path)
    result = runner.invoke(app, ["build", str(root), "-o", str(tmp_path / "k.sfmap.zip"),
                                 "--local", "--json"])
    assert result.exit_code == 0, result.output
    assert validate(tmp_path / "k.sfmap.zip").valid
    reference = kapture_csv.kapture_from_dir(str(root))
    rig = reference.rigs["kinect"]["kinect_rgb"]
    with open_map(tmp_path / "k.sfmap.zip") as m:
        assert len(m) == 6 and m.frames.has_depth.all()
        for timestamp, poses in reference.trajectories.items():
            name = reference.records_camera[timestamp]["kinect_rgb"]
            frame = m.frame(name.removesuffix(".jpg").replace("/", "-"))
            cam_from_world = kapture_pose_matrix(rig) @ kapture_pose_matrix(poses["kinect"])
            np.testing.assert_allclose(frame.T_world_cam, np.linalg.inv(cam_from_world),
                                       atol=1e-9)
            # 7-Scenes pose.txt is the depth camera's camera-to-world; the colour camera sits
            # 2.6 cm from it on the rig.
            seven = np.loadtxt(shared_data(*STAIRS, "microsoft", "stairs",
                                           name.replace(".color.jpg", ".pose.txt")))
            offset = np.linalg.norm(frame.t_world_cam - seven[:3, 3])
            assert 0.02 < offset < 0.03
            median = np.nanmedian(m.depth(frame.frame_id).metres)
            assert 1.0 < median < 3.5  # a staircase seen from 1.5-2.5 m


def kapture_pose_matrix(pose) -> np.ndarray:
    """4x4 matrix of a kapture PoseTransform (its own w-first quaternion and translation)."""
    return pose_matrix(np.asarray(pose.t_raw, float), np.asarray(pose.r_raw, float))


def test_kapture_gnss_records_become_fixes(tmp_path):
    root = _kapture_with_depth(tmp_path)
    sensors = root / "sensors"
    with open(sensors / "sensors.txt", "a") as out:
        out.write("gps0, phone gps, gnss, EPSG:4326\n")
    (sensors / "records_gnss.txt").write_text(
        "# kapture format: 1.1\n# timestamp, device_id, x, y, z, utc, dop\n"
        "3, gps0, 13.1954, 55.6982, 37.0, 0, 2.5\n4, gps0, 13.1955, 55.6983, 38.0, 0, 0\n")
    dataset = kapture.load(root)
    fixes = dataset.fixes
    assert fixes is not None and len(fixes) == 2
    np.testing.assert_allclose(fixes.lat_deg, [55.6982, 55.6983])
    np.testing.assert_allclose(fixes.lon_deg, [13.1954, 13.1955])
    assert fixes.sigma_h_m.tolist() == [2.5, 5.0]  # DOP x 1 m, else the default
    assert fixes.time_ns.tolist() == [3, 4]


def test_kapture_bad_trajectory_line_names_file_and_line(tmp_path):
    root = _kapture_with_depth(tmp_path)
    path = root / "sensors" / "trajectories.txt"
    lines = path.read_text().splitlines()
    lines[3] = "4, kinect, 2.0, 0.0, 0.0, 0.0, 0, 0, 0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SourceError, match=r"trajectories.txt:4: quaternion norm"):
        build(root, tmp_path / "x.sfmap.h5", datum=Datum.local())
    assert not (tmp_path / "x.sfmap.h5").exists()


def test_kapture_images_elsewhere_do_not_move_the_depth_records(tmp_path):
    root = _kapture_with_depth(tmp_path)
    images = tmp_path / "photos"
    for image in (root / "sensors" / "records_data").rglob("*.color.jpg"):
        target = images / image.parent.name / image.name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(image, target)
    result = runner.invoke(app, ["build", str(root), "-o", str(tmp_path / "k.sfmap.h5"),
                                 "--local", "--images", str(images), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["frames_with_depth"] == 6 and not summary["without_depth"]


def _cells(path: Path) -> list[np.ndarray]:
    with open_map(path) as sfmap:
        return [np.where(sfmap.depth(i).valid, sfmap.depth(i).metres, np.nan)
                for i in range(len(sfmap))]


def test_kapture_reconstruction_points_are_the_colmap_models_sparse_depth(tmp_path):
    """The maupertuis sample holds the same reconstruction as kapture (points3d.txt,
    observations.txt) and as a COLMAP model: both imports give the same depth cells."""
    root = shared_data("kapture_samples", "maupertuis")
    summary = build(root / "kapture", tmp_path / "k.sfmap.h5", datum=Datum.local())
    assert summary.frames_with_depth == 4
    build(root / "colmap" / "reconstruction", tmp_path / "c.sfmap.h5", format="colmap",
          datum=Datum.local(), importer_options={"images": root / "colmap" / "images"})
    for ours, theirs in zip(_cells(tmp_path / "k.sfmap.h5"), _cells(tmp_path / "c.sfmap.h5"),
                            strict=True):
        assert np.isfinite(ours).sum() > 500
        assert np.array_equal(np.isfinite(ours), np.isfinite(theirs))
        assert np.allclose(ours[np.isfinite(ours)], theirs[np.isfinite(theirs)], rtol=1e-6)
    # without observations.txt, each image takes the points it sees: the observed ones and more
    source = tmp_path / "no-observations"
    shutil.copytree(root / "kapture", source,
                    ignore=shutil.ignore_patterns("observations.txt", "keypoints",
                                                  "descriptors", "matches"))
    build(source, tmp_path / "seen.sfmap.h5", datum=Datum.local())
    for seen, observed in zip(_cells(tmp_path / "seen.sfmap.h5"),
                              _cells(tmp_path / "k.sfmap.h5"), strict=True):
        both = np.isfinite(seen) & np.isfinite(observed)
        assert both.sum() > 0.8 * np.isfinite(observed).sum()
        assert np.median(np.abs(seen[both] / observed[both] - 1)) < 0.01


def test_kapture_observations_of_a_point_that_does_not_exist_are_refused(tmp_path):
    root = shared_data("kapture_samples", "maupertuis")
    source = tmp_path / "k"
    shutil.copytree(root / "kapture", source, ignore=shutil.ignore_patterns(
        "keypoints", "descriptors", "matches"))
    observations = source / "reconstruction" / "observations.txt"
    observations.write_text(observations.read_text() + "5000, SIFT, 00.jpg, 1\n")
    with pytest.raises(SourceError, match=r"observations.txt:\d+: point3d_id 5000 is not a row"):
        build(source, tmp_path / "out.sfmap.h5", datum=Datum.local())
