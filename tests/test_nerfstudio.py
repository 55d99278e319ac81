"""nerfstudio / instant-ngp ``transforms.json`` both ways (issue 28): the two real phone
captures import with the OpenGL-to-OpenCV flip, the half-pixel shift and the 1/4-scale
images right (checked by projecting the capture's own point cloud), and a map exported with
``--to nerfstudio`` imports back to the same poses and intrinsics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sfmap_format import Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.common.ply import read_ply_vertices
from sfmap_tools.exporters import export_nerfstudio
from sfmap_tools.importers import detect_format, nerfstudio

from .conftest import SHARED_DATA
from .tiling_helpers import write_street_map

SAMPLES = SHARED_DATA / "formats" / "nerfstudio_transforms"
NS = SAMPLES / "ns_process_data_phone_photos"
NGP = SAMPLES / "instant_ngp_colmap2nerf_phone"
needs_samples = pytest.mark.skipif(not NS.is_dir() or not NGP.is_dir(),
                                   reason=f"{SAMPLES}: the real samples are absent")


def _ply_points(path):
    lines = path.read_text().splitlines()
    start = lines.index("end_header") + 1
    return np.array([[float(v) for v in line.split()[:3]] for line in lines[start:]])


@needs_samples
def test_ns_process_data_capture_imports_with_its_point_cloud_in_front(tmp_path):
    assert detect_format(NS) == "nerfstudio"
    summary = build(NS, tmp_path / "ns.sfmap.h5", datum=Datum.local())
    # 111 frames in the file, the 11 whose images the sample keeps
    assert (summary.frames_read, summary.frames_written) == (111, 11)
    assert any("scaled to the images" in w for w in summary.warnings)
    cloud = _ply_points(NS / "sparse_pc.ply")
    with open_map(tmp_path / "ns.sfmap.h5") as sfmap:
        camera = sfmap.cameras[str(sfmap.frames.camera_id[0])]
        assert (camera.width, camera.height) == (1428, 1071)  # the 1/4-scale images
        # 5712 x 4284 intrinsics at 1/4, in sfmap's integer pixel centres
        assert camera.params[2] == pytest.approx((2851.0176185648115 - 0.5 + 0.5) / 4 - 0.5)
        for i in range(len(sfmap)):
            T = sfmap.frame(i).T_world_cam
            local = (cloud - T[:3, 3]) @ T[:3, :3]
            in_front = local[:, 2] > 0
            pixels, ok = camera.project(local[in_front])
            inside = ok & (pixels[:, 0] >= 0) & (pixels[:, 0] < camera.width) & \
                (pixels[:, 1] >= 0) & (pixels[:, 1] < camera.height)
            # the cloud lies in front of every camera and mostly inside its image
            assert in_front.mean() > 0.9 and inside.mean() > 0.5, (i, in_front.mean())


@needs_samples
def test_instant_ngp_capture_imports_looking_at_its_centre(tmp_path):
    summary = build(NGP, tmp_path / "ngp.sfmap.h5", datum=Datum.local())
    assert (summary.frames_read, summary.frames_written) == (81, 27)
    with open_map(tmp_path / "ngp.sfmap.h5") as sfmap:
        assert not sfmap.datum.is_metric  # scale unknown, as colmap2nerf leaves it
        centres = sfmap.frames.T_world_cam[:, :3, 3]
        forward = sfmap.frames.T_world_cam[:, :3, 2]
        to_origin = -centres / np.linalg.norm(centres, axis=1, keepdims=True)
        # colmap2nerf points every camera at the scene centre, the origin
        assert np.median(np.sum(forward * to_origin, axis=1)) > 0.99


def test_an_exported_map_imports_back_unchanged(tmp_path):
    points = np.stack([np.arange(6.0) * 2.0, np.zeros(6)], 1)
    street = write_street_map(tmp_path / "s.sfmap.h5", points, np.ones(6, int),
                              without_depth=frozenset({2}))
    out = tmp_path / "ns"
    report = export_nerfstudio(street, out)
    assert (report.images, report.depth_images) == (6, 5)
    transforms = json.loads((out / "transforms.json").read_text())
    assert transforms["camera_model"] == "PINHOLE" and len(transforms["frames"]) == 6
    back = tmp_path / "back.sfmap.h5"
    build(out, back, datum=Datum.local("metric"))
    with open_map(street) as a, open_map(back) as b:
        assert np.abs(a.frames.T_world_cam - b.frames.T_world_cam).max() < 1e-9
        camera_a, camera_b = a.cameras["cam"], b.cameras[str(b.frames.camera_id[0])]
        assert camera_b.model == camera_a.model
        assert np.allclose(camera_b.params, camera_a.params, atol=1e-12, rtol=0)
        # frame 2 had no depth: the cloud of the others' depth gives it the wall it sees
        assert not a.frames.has_depth[2] and all(b.frames.has_depth)
        assert np.allclose(b.depth(2).metres[b.depth(2).valid], 15.0, atol=0.3)
        depth_b = b.depth(0)  # the wall at 15 m (the map), on build's own grid
        assert depth_b.valid.mean() > 0.9
        assert np.abs(depth_b.metres[depth_b.valid] - 15.0).max() < 0.02


def test_the_exported_cloud_is_the_depth_and_imports_as_sparse_depth(tmp_path):
    points = np.stack([np.arange(6.0) * 2.0, np.zeros(6)], 1)
    street = write_street_map(tmp_path / "s.sfmap.h5", points, np.ones(6, int))
    out = tmp_path / "ns"
    report = export_nerfstudio(street, out, voxel=0.5)
    transforms = json.loads((out / "transforms.json").read_text())
    assert transforms["ply_file_path"] == "sparse_pc.ply"
    cloud = read_ply_vertices(out / "sparse_pc.ply")
    assert len(cloud) == report.points > 100
    with open_map(street) as sfmap:
        # every point lies on the wall the frames see at 15 m
        T = sfmap.frames.T_world_cam[0]
        assert np.allclose(((cloud - T[:3, 3]) @ T[:3, :3])[:, 2], 15.0, atol=0.3)
    # the depth files win over the cloud: the dataset's depth is not sparse SfM points
    assert not nerfstudio.load(out).sparse_depth
    for frame in transforms["frames"]:  # without its depth files, the cloud is the depth
        del frame["depth_file_path"]
    (out / "transforms.json").write_text(json.dumps(transforms))
    assert nerfstudio.load(out).sparse_depth
    back = tmp_path / "back.sfmap.h5"
    summary = build(out, back, datum=Datum.local("metric"))
    assert summary.frames_with_depth == 6
    with open_map(back) as sfmap:
        depth = sfmap.depth(3)
        assert depth.valid.mean() > 0.01
        assert np.allclose(depth.metres[depth.valid], 15.0, atol=0.3)
    assert export_nerfstudio(write_street_map(tmp_path / "bare.sfmap.h5", points,
                                              np.ones(6, int), without_depth=frozenset(range(6))),
                             tmp_path / "bare").points == 0
    assert not (tmp_path / "bare" / "sparse_pc.ply").exists()
