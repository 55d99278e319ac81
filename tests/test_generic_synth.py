"""The generic import layout and the synthetic street generator."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Datum, open_map, validate
from sfmap_format.geodesy import geodetic2ecef
from sfmap_format.pose import invert_pose, matrix_to_quat_wxyz, pose_matrix, quat_wxyz_to_xyzw
from sfmap_tools.build import SourceError, build
from sfmap_tools.cli.app import app
from sfmap_tools.synth import SynthConfig, generate

runner = CliRunner()
KNOWN_T = pose_matrix(np.array([3.0, -1.0, 0.5]), np.array([0.8, 0.2, -0.4, 0.4]) /
                      np.linalg.norm([0.8, 0.2, -0.4, 0.4]))


def _layout(root: Path, *, convention: str = "camera_to_world", kind: str = "tum",
            depth: str | None = None, datum=None, frames: int = 3) -> Path:
    """A generic source whose frame i has pose KNOWN_T shifted by i metres along x."""
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(0)
    rows = []
    for i in range(frames):
        T = KNOWN_T.copy()
        T[0, 3] += i
        stored = invert_pose(T) if convention == "world_to_camera" else T
        cv2.imwrite(str(root / "images" / f"{i:03d}.png"),
                    rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
        if kind == "tum":
            q = quat_wxyz_to_xyzw(matrix_to_quat_wxyz(stored[:3, :3]))
            rows.append(f"{i * 0.1:.3f} {' '.join(map(repr, stored[:3, 3].tolist()))} "
                        f"{' '.join(map(repr, q.tolist()))}")
        else:
            rows.append(" ".join(repr(v) for v in stored[:3].ravel().tolist()))
        z = np.full((48, 64), 4.0 + i)
        z[:10] = 0.0  # invalid rows
        if depth == "npy":
            np.save(root / "depth" / f"{i:03d}.npy", z.astype(np.float32))
        elif depth == "png16":
            cv2.imwrite(str(root / "depth" / f"{i:03d}.png"), (z / 0.001).astype(np.uint16))
    (root / "poses.txt").write_text("\n".join(rows) + "\n")
    (root / "images.txt").write_text("".join(f"{i * 0.1:.3f} images/{i:03d}.png\n"
                                             for i in range(frames)))
    (root / "camera.json").write_text(json.dumps(
        {"model": "PINHOLE", "width": 64, "height": 48, "params": [50, 50, 31.5, 23.5]}))
    manifest = {"layout": "sfmap-import/1", "camera": "camera.json", "images": "images",
                "poses": {"file": "poses.txt", "format": kind, "convention": convention}}
    if depth:
        manifest["depth"] = {"folder": "depth", "encoding": depth, "unit_m": 0.001}
    if datum is not None:
        manifest["datum"] = datum
    (root / "sfmap-import.json").write_text(json.dumps(manifest))
    return root


@pytest.mark.parametrize("convention", ["camera_to_world", "world_to_camera"])
@pytest.mark.parametrize("kind", ["tum", "kitti"])
def test_generic_pose_conventions_round_trip(tmp_path, convention, kind):
    source = _layout(tmp_path / "src", convention=convention, kind=kind)
    summary = build(source, tmp_path / "m.sfmap.h5", datum=Datum.local())
    assert summary.format == "generic" and summary.frames_written == 3
    with open_map(tmp_path / "m.sfmap.h5") as m:
        for i in range(3):
            expected = KNOWN_T.copy()
            expected[0, 3] += i
            np.testing.assert_allclose(m.frame(i).T_world_cam, expected, atol=1e-9)


@pytest.mark.parametrize("encoding", ["npy", "png16"])
def test_generic_depth_becomes_the_grid_median(tmp_path, encoding):
    source = _layout(tmp_path / "src", depth=encoding)
    build(source, tmp_path / "m.sfmap.h5", datum=Datum.local())
    with open_map(tmp_path / "m.sfmap.h5") as m:
        for i in range(3):
            grid = m.depth(i)
            metres = grid.metres[grid.valid]
            np.testing.assert_allclose(metres, 4.0 + i, atol=0.01)
            assert not grid.valid[0].any() and grid.valid[-1].all()  # invalid rows stay invalid


def test_generic_datum_from_ecef_and_geodetic(tmp_path):
    ecef = geodetic2ecef(48.1, 11.6, 520.0).tolist()
    source = _layout(tmp_path / "a", datum={"ecef_m": ecef})
    build(source, tmp_path / "a.sfmap.h5")
    with open_map(tmp_path / "a.sfmap.h5") as m:
        assert m.datum.origin == pytest.approx((48.1, 11.6, 520.0), abs=1e-6)
    source = _layout(tmp_path / "b", datum={"lat_deg": 1.5, "lon_deg": 2.5, "height_m": 3.0})
    build(source, tmp_path / "b.sfmap.h5")
    with open_map(tmp_path / "b.sfmap.h5") as m:
        assert m.datum.origin == (1.5, 2.5, 3.0)


def test_generic_bad_input_names_the_file_and_key(tmp_path):
    source = _layout(tmp_path / "src")
    manifest = json.loads((source / "sfmap-import.json").read_text())
    del manifest["poses"]["convention"]
    (source / "sfmap-import.json").write_text(json.dumps(manifest))
    with pytest.raises(SourceError, match=r"sfmap-import.json: 'poses.convention'"):
        build(source, tmp_path / "m.sfmap.h5", datum=Datum.local())
    assert not (tmp_path / "m.sfmap.h5").exists()
    source = _layout(tmp_path / "late")
    (source / "images.txt").write_text("0.000 images/000.png\n0.100 images/001.png\n"
                                       "9.000 images/002.png\n")
    summary = build(source, tmp_path / "late.sfmap.h5", datum=Datum.local())
    assert summary.frames_written == 2 and summary.dropped == {"no pose within 0.02 s": 1}
    source = _layout(tmp_path / "kitti", kind="kitti")
    (source / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(SourceError, match="1 pose rows for 3 images"):
        build(source, tmp_path / "k.sfmap.h5", datum=Datum.local())


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path.name != "scene.json":
            h.update(path.relative_to(folder).as_posix().encode())
            h.update(path.read_bytes())
    return h.hexdigest()


SMALL = SynthConfig(length_m=40, sessions=2, width=160, height=120, rate_hz=2.0, seed=7)


def test_synth_is_deterministic_and_sessions_overlap_at_other_times(tmp_path):
    first = generate(tmp_path / "a", SMALL)
    generate(tmp_path / "b", SMALL)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    other = SynthConfig(**{**SMALL.__dict__, "seed": 8})
    generate(tmp_path / "c", other)
    assert _digest(tmp_path / "c") != _digest(tmp_path / "a")
    a, b = first["sessions"]
    assert a["extra"]["route_end_m"] > b["extra"]["route_start_m"]  # overlapping stretches
    assert b["time_start_ns"] - a["time_start_ns"] > 86400 * 10**9
    assert a["lighting"] != b["lighting"] and a["lane_offset_m"] != b["lane_offset_m"]
    with pytest.raises(FileExistsError):
        generate(tmp_path / "a", SMALL)


def test_synth_depth_is_exact_and_odometry_drifts(tmp_path):
    scene = generate(tmp_path / "s", SMALL)
    folder = tmp_path / "s" / "session-a"
    camera = SMALL.camera
    (fx, fy), (cx, cy) = camera.focal, camera.principal_point
    depth = cv2.imread(str(folder / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED) * 0.002
    # Camera 1.6 m above flat ground, level: a ground pixel in row v lies at z = 1.6 fy / (v - cy).
    v = camera.height - 1
    assert depth[v, camera.width // 2] == pytest.approx(1.6 * fy / (v - cy), abs=0.002)
    assert (depth[0] == 0).any()  # sky
    truth = np.loadtxt(folder / "groundtruth.txt")
    odometry = np.loadtxt(folder / "poses.txt")
    assert len(truth) == len(odometry) == scene["sessions"][0]["frames"]
    step_truth = np.linalg.norm(np.diff(truth[:, 1:4], axis=0), axis=1)
    step_odo = np.linalg.norm(np.diff(odometry[:, 1:4], axis=0), axis=1)
    assert np.allclose(step_truth, SMALL.speed_mps / SMALL.rate_hz, rtol=0.05)
    assert not np.allclose(step_odo, step_truth, rtol=1e-4)  # noisy
    assert np.allclose(odometry[0, 1:8], [0, 0, 0, 0, 0, 0, 1])  # starts at identity
    del fx, cx


def test_synth_sessions_build_and_georeference(tmp_path):
    generate(tmp_path / "s", SMALL)
    result = runner.invoke(app, ["build", str(tmp_path / "s" / "session-a"), "-o",
                                 str(tmp_path / "a.sfmap.h5"), "--georef", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["frames_written"] == summary["frames_with_depth"] > 5
    assert validate(tmp_path / "a.sfmap.h5").valid
    with open_map(tmp_path / "a.sfmap.h5") as m:
        assert m.datum.is_geodetic and m.sessions["session-a"].time_system == "UTC"


def test_synth_cli_refuses_existing_output(tmp_path):
    (tmp_path / "scene").mkdir()
    result = runner.invoke(app, ["synth", str(tmp_path / "scene"), "--length", "20"])
    assert result.exit_code == 2 and "overwrite" in result.output


def test_generic_depth_of_another_resolution_is_resampled_through_scaled_intrinsics(tmp_path):
    """Phone LiDAR style: depth at a quarter of the image size, same aspect ratio."""
    source = _layout(tmp_path / "src", depth="npy")
    for i in range(3):
        np.save(source / "depth" / f"{i:03d}.npy", np.full((12, 16), 4.0 + i, np.float32))
    summary = build(source, tmp_path / "m.sfmap.h5", datum=Datum.local())
    assert summary.frames_with_depth == 3 and not summary.without_depth
    with open_map(tmp_path / "m.sfmap.h5") as m:
        for i in range(3):
            grid = m.depth(i)
            np.testing.assert_allclose(grid.metres[grid.valid], 4.0 + i, atol=0.01)
            assert grid.valid.mean() > 0.9
    np.save(source / "depth" / "000.npy", np.full((16, 16), 4.0, np.float32))
    (source / "depth" / "001.npy").unlink()
    (source / "depth" / "002.npy").write_bytes(b"not an npy file")
    summary = build(source, tmp_path / "n.sfmap.h5", datum=Datum.local())
    assert summary.frames_with_depth == 0
    reasons = " | ".join(summary.without_depth)
    assert "depth image 16x16 does not have the image's aspect ratio (64x48)" in reasons
    assert "depth file missing" in reasons and "unreadable" in reasons
    assert summary.without_depth_examples["depth file missing"] == ["001.npy"]


def test_generic_points_give_frames_without_depth_the_points_they_see(tmp_path):
    from sfmap_tools.common.ply import write_ply_vertices

    source = _layout(tmp_path / "src", frames=3)
    # a wall 4 m in front of frame 0 (its camera frame lifted into the world), 20 cm grid
    x, y = np.meshgrid(np.arange(-3, 3, 0.2), np.arange(-2, 2, 0.2))
    wall = np.stack([x.ravel(), y.ravel(), np.full(x.size, 4.0)], 1)
    world = wall @ KNOWN_T[:3, :3].T + KNOWN_T[:3, 3]
    write_ply_vertices(source / "points.ply", world, np.zeros((len(world), 3), np.uint8))
    manifest = json.loads((source / "sfmap-import.json").read_text())
    manifest["points"] = "points.ply"
    (source / "sfmap-import.json").write_text(json.dumps(manifest))
    summary = build(source, tmp_path / "m.sfmap.h5", datum=Datum.local())
    assert summary.frames_with_depth == 3
    normal = KNOWN_T[:3, 2]  # the wall: normal . X = normal . t0 + 4
    with open_map(tmp_path / "m.sfmap.h5") as sfmap:
        assert np.allclose(sfmap.depth(0).metres[sfmap.depth(0).valid], 4.0, atol=0.01)
        for i in range(3):
            depth, T = sfmap.depth(i), sfmap.frames.T_world_cam[i]
            v, u = np.nonzero(depth.valid)
            rays = depth.camera.normalised_rays(np.column_stack([u, v]).astype(float))
            z = depth.metres[v, u].astype(float)
            cells = np.column_stack([rays * z[:, None], z]) @ T[:3, :3].T + T[:3, 3]
            # every cell lies on the wall (to the grid's centimetre unit)
            assert len(cells) > 10, i
            assert np.abs(cells @ normal - normal @ KNOWN_T[:3, 3] - 4.0).max() < 0.05, i
    manifest["points"] = "nowhere.ply"
    (source / "sfmap-import.json").write_text(json.dumps(manifest))
    with pytest.raises(SourceError, match="nowhere.ply: no such file"):
        build(source, tmp_path / "n.sfmap.h5", datum=Datum.local())
    manifest["points"] = "x" * 300 + ".ply"  # longer than a file name may be
    (source / "sfmap-import.json").write_text(json.dumps(manifest))
    with pytest.raises(SourceError, match="no such file"):
        build(source, tmp_path / "n.sfmap.h5", datum=Datum.local())
    manifest["points"] = "../points.ply"
    (source / "sfmap-import.json").write_text(json.dumps(manifest))
    with pytest.raises(SourceError, match="outside the source folder"):
        build(source, tmp_path / "n.sfmap.h5", datum=Datum.local())
