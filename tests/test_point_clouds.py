"""Point clouds without visibility lists (issue 26): the PLY reader in every encoding and
against bad files, and the visibility rule that turns a cloud into each frame's sparse depth,
on a generated scene and on the real ``ns-process-data`` capture's ``sparse_pc.ply``."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sfmap_format import Camera, Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.common.ply import read_ply_vertices
from sfmap_tools.depth.visibility import visible_points
from sfmap_tools.importers.base import SourceError

from .conftest import SHARED_DATA

NS = SHARED_DATA / "formats" / "nerfstudio_transforms" / "ns_process_data_phone_photos"
needs_capture = pytest.mark.skipif(not (NS / "sparse_pc.ply").is_file(),
                                   reason=f"{NS}: the real ns-process-data capture is absent")


def _write_ply(path, points, encoding="ascii"):
    header = (f"ply\nformat {encoding} 1.0\ncomment made by a test\n"
              f"element vertex {len(points)}\nproperty double x\nproperty float y\n"
              "property float z\nproperty uchar red\nend_header\n")
    if encoding == "ascii":
        body = "".join(f"{float(x)!r} {float(y)!r} {float(z)!r} 7\n"
                       for x, y, z in points).encode()
    else:
        order = "<" if encoding == "binary_little_endian" else ">"
        rows = np.zeros(len(points), dtype=[("x", order + "f8"), ("y", order + "f4"),
                                            ("z", order + "f4"), ("red", "u1")])
        rows["x"], rows["y"], rows["z"] = points[:, 0], points[:, 1], points[:, 2]
        body = rows.tobytes()
    path.write_bytes(header.encode() + body)
    return path


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_vertices_read_in_every_encoding(tmp_path, encoding):
    points = np.random.default_rng(3).normal(size=(50, 3)).astype(np.float32).astype(float)
    read = read_ply_vertices(_write_ply(tmp_path / "c.ply", points, encoding))
    assert read.shape == (50, 3)
    assert np.array_equal(read, points)


@pytest.mark.parametrize("change, message", [
    (lambda b: b.replace(b"ply\n", b"PLY?\n", 1), "not a PLY file"),
    (lambda b: b.replace(b"format binary_little_endian 1.0\n", b""), "names no format"),
    (lambda b: b.replace(b"end_header\n", b""), "is not PLY"),
    (lambda b: b.replace(b"element vertex 50", b"element vertex 5000000"), "declares 5000000"),
    (lambda b: b.replace(b"property float z", b"property float w"), "no x, y and z"),
    (lambda b: b.replace(b"property uchar red", b"property list uchar int red"), "list"),
    (lambda b: b.replace(b"element vertex", b"element face 0\nelement vertex"), "first element"),
    (lambda b: b.replace(b"property double x", b"property quad x"), "is not PLY"),
])
def test_a_bad_ply_is_refused_by_name(tmp_path, change, message):
    good = _write_ply(tmp_path / "c.ply", np.ones((50, 3)), "binary_little_endian")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(change(good.read_bytes()))
    with pytest.raises(SourceError, match=message) as raised:
        read_ply_vertices(bad)
    assert "bad.ply" in str(raised.value)


def test_short_ascii_ply_is_refused(tmp_path):
    path = _write_ply(tmp_path / "c.ply", np.ones((40, 3)))
    path.write_bytes(path.read_bytes().replace(b"element vertex 40", b"element vertex 41"))
    with pytest.raises(SourceError, match="40 vertex lines, the header declares 41"):
        read_ply_vertices(path)


def test_points_behind_a_nearer_surface_are_hidden():
    camera = Camera.pinhole("cam", 640, 480, 500.0, 500.0, 319.5, 239.5)
    grid = np.stack(np.meshgrid(np.linspace(-6, 6, 121), np.linspace(-4, 4, 81)), -1)
    wall = np.concatenate([grid.reshape(-1, 2), np.full((grid[..., 0].size, 1), 10.0)], 1)
    board = wall[(np.abs(wall[:, 0]) < 1.5) & (np.abs(wall[:, 1]) < 1.5)].copy()
    board[:, 2] = 5.0
    board[:, :2] *= 0.5  # the same part of the image as the wall's 3 m x 3 m behind it
    behind_camera = np.array([[0.0, 0.0, -3.0]])
    world = np.concatenate([wall, board, behind_camera])
    T = np.eye(4)
    T[:3, 3] = [2.0, 1.0, 0.0]  # the camera moved: points go through its pose
    seen = visible_points(world + T[:3, 3], T, camera)
    assert np.all(seen[:, 2] > 0)
    pixels, _ = camera.project(seen)
    assert pixels.min() >= -0.5 and pixels[:, 0].max() < 639.5 and pixels[:, 1].max() < 479.5
    # the board is seen whole; the wall only where the board does not cover it
    assert np.sum(seen[:, 2] == 5.0) == len(board)
    on_wall = seen[seen[:, 2] == 10.0]
    hidden = (np.abs(on_wall[:, 0]) < 1.4) & (np.abs(on_wall[:, 1]) < 1.4)
    assert not hidden.any()
    wall_in_view = np.abs(wall[:, 0]) * 50 < 320 - 8
    assert len(on_wall) > 0.8 * (wall_in_view.sum() - len(board))


@needs_capture
def test_the_capture_cloud_gives_every_photo_the_points_it_sees(tmp_path):
    summary = build(NS, tmp_path / "ns.sfmap.h5", datum=Datum.local())
    assert summary.frames_with_depth == 11
    lines = (NS / "sparse_pc.ply").read_text().splitlines()
    table = np.array([line.split() for line in lines[lines.index("end_header") + 1:]], float)
    cloud, grey = table[:, :3], table[:, 3:] @ [0.299, 0.587, 0.114]
    assert np.allclose(read_ply_vertices(NS / "sparse_pc.ply"), cloud, atol=1e-6)
    with open_map(tmp_path / "ns.sfmap.h5") as sfmap:
        camera = sfmap.cameras[str(sfmap.frames.camera_id[0])]
        for i in range(0, len(sfmap), 5):
            T = sfmap.frames.T_world_cam[i]
            seen = {tuple(p) for p in np.round(visible_points(cloud, T, camera), 9)}
            local = (cloud - T[:3, 3]) @ T[:3, :3]
            pixels, ok = camera.project(local)
            inside = ok & (local[:, 2] > 0) & (pixels >= 0).all(1) & \
                (pixels[:, 0] < camera.width - 1) & (pixels[:, 1] < camera.height - 1)
            kept = np.array([tuple(p) in seen for p in np.round(local, 9)]) & inside
            image = cv2.cvtColor(sfmap.image(i), cv2.COLOR_RGB2GRAY).astype(float)
            at = np.rint(np.clip(np.nan_to_num(pixels, nan=-1.0), -1, 1e6)).astype(int)
            shade = image[at[:, 1].clip(0, camera.height - 1), at[:, 0].clip(0, camera.width - 1)]
            looks_like = [np.corrcoef(grey[m], shade[m])[0, 1] for m in (kept, inside & ~kept)]
            # the points kept look like the photo there; the ones hidden much less so
            assert looks_like[0] > 0.55 and looks_like[1] < looks_like[0] - 0.2, looks_like
            assert kept.sum() > 0.4 * inside.sum()
            # and they are the frame's sparse depth: cells where the grid has them
            assert sfmap.depth(i).valid.mean() > 0.05
