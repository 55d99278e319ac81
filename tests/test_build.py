"""sfmap build: importer conventions, depth gridding, real data, bad input."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Camera, Datum, open_map, validate
from sfmap_format.pose import matrix_to_quat_wxyz, quat_wxyz_to_matrix, quat_wxyz_to_xyzw
from sfmap_tools.build import SourceError, build
from sfmap_tools.cli.app import app
from sfmap_tools.depth.grids import backproject_depth, grid_camera, points_to_grid

from .conftest import shared_data

runner = CliRunner()
KNOWN_Q = np.array([0.9, 0.1, -0.3, 0.2])
KNOWN_R = quat_wxyz_to_matrix(KNOWN_Q / np.linalg.norm(KNOWN_Q))
KNOWN_T = np.array([1.5, -2.0, 30.25])


def _write_kitti(root: Path, frames: int = 3, corrupt_pose: bool = False) -> Path:
    (root / "image_0").mkdir(parents=True)
    p0 = "700 0 320 0 0 700 120 0 0 0 1 0"
    (root / "calib.txt").write_text(f"P0: {p0}\nP1: 700 0 320 -350 0 700 120 0 0 0 1 0\n")
    rows = []
    for i in range(frames):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = KNOWN_R, KNOWN_T + [0, 0, i]
        if corrupt_pose and i == 1:
            T[0, 0] *= 1.5
        rows.append(" ".join(f"{v:.12e}" for v in T[:3].reshape(-1)))
        image = np.random.default_rng(i).integers(0, 255, (240, 640), dtype=np.uint8)
        cv2.imwrite(str(root / "image_0" / f"{i:06d}.png"), image)
    (root / "poses.txt").write_text("\n".join(rows) + "\n")
    return root


def test_kitti_camera_to_world_round_trips(tmp_path):
    source = _write_kitti(tmp_path / "seq")
    summary = build(source, tmp_path / "k.sfmap.h5", datum=Datum.local())
    assert summary.frames_written == 3 and summary.without_depth["source has no depth"] == 3
    assert any("10 Hz" in w for w in summary.warnings)
    with open_map(tmp_path / "k.sfmap.h5") as m:
        frame = m.frame(0)
        assert np.allclose(frame.t_world_cam, KNOWN_T)
        assert np.allclose(quat_wxyz_to_matrix(frame.q_world_cam), KNOWN_R, atol=1e-9)
        assert m.frames.timestamp_ns[2] == 200_000_000
        assert m.cameras["cam0"].params == (700.0, 700.0, 320.0, 120.0)


def test_non_orthonormal_rotation_is_a_counted_drop(tmp_path):
    source = _write_kitti(tmp_path / "seq", corrupt_pose=True)
    summary = build(source, tmp_path / "k.sfmap.h5", datum=Datum.local())
    assert summary.frames_written == 2
    assert summary.dropped == {"rotation is not orthonormal": 1}
    assert summary.examples["rotation is not orthonormal"] == ["seq-000001"]


def test_wrong_size_image_is_dropped_and_unparseable_poses_fail(tmp_path):
    source = _write_kitti(tmp_path / "seq")
    cv2.imwrite(str(source / "image_0" / "000002.png"), np.zeros((100, 100), np.uint8))
    summary = build(source, tmp_path / "k.sfmap.h5", datum=Datum.local())
    assert sum(summary.dropped.values()) == 1 and "size differs" in next(iter(summary.dropped))
    (source / "poses.txt").write_text("1 2 three\n")
    with pytest.raises(SourceError, match=r"poses.txt:1"):
        build(source, tmp_path / "k2.sfmap.h5", datum=Datum.local())
    assert not (tmp_path / "k2.sfmap.h5").exists()


def test_tum_quaternion_order_and_association(tmp_path):
    root = tmp_path / "rgbd_fr2_test"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    q_xyzw = quat_wxyz_to_xyzw(matrix_to_quat_wxyz(KNOWN_R))
    lines = []
    for i in range(3):
        t = 1311868164.0 + i * 0.033
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.full((480, 640, 3), 90, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.full((480, 640), 10000, np.uint16))
        lines.append(f"{t:.6f} rgb/{t:.6f}.png {t + 0.001:.6f} depth/{t:.6f}.png {t + 0.002:.6f} "
                     + " ".join(f"{v:.9f}" for v in (*KNOWN_T, *q_xyzw)))
    (root / "associate.txt").write_text("\n".join(lines) + "\n")
    summary = build(root, tmp_path / "t.sfmap.zip", datum=Datum.local())
    assert summary.frames_with_depth == 3
    with open_map(tmp_path / "t.sfmap.zip") as m:
        frame = m.frame(1)
        assert np.allclose(frame.t_world_cam, KNOWN_T, atol=1e-8)
        assert np.allclose(quat_wxyz_to_matrix(frame.q_world_cam), KNOWN_R, atol=1e-8)
        assert m.frames.time_system[0] == "UTC"
        depth = m.depth(0)
        centre = depth.metres[depth.counts.shape[0] // 2, depth.counts.shape[1] // 2]
        assert abs(centre - 2.0) < 0.011  # 10000 / 5000 m


def test_points_to_grid_takes_the_median_and_counts():
    camera = Camera.pinhole("c", 64, 48, 50, 50, 31.5, 23.5)
    grid = grid_camera(camera, 8)
    assert (grid.width, grid.height) == (8, 6)
    depth = np.full((48, 64), 10.0)
    depth[:2, :8] = 20.0  # a quarter of the top-left 8x8 cell is farther
    depth[40:, 56:] = np.nan  # bottom-right cell invalid
    cells = points_to_grid(backproject_depth(depth, camera), grid, min_samples=4)
    assert cells[0, 0] == pytest.approx(10.0) and cells[2, 3] == pytest.approx(10.0)
    assert np.isnan(cells[5, 7])


def test_importer_options_apply_when_the_format_is_detected(tmp_path):
    source = _write_kitti(tmp_path / "seq")
    right = source / "image_1"
    right.mkdir()
    for image in (source / "image_0").iterdir():
        (right / image.name).write_bytes(image.read_bytes())
    result = runner.invoke(app, ["build", str(source), "-o", str(tmp_path / "a.sfmap.h5"),
                                 "--local", "--depth", "none", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["frames_with_depth"] == 0
    assert summary["without_depth"] == {"source has no depth": 3}


#: KITTI 06 frames with stereo depth that two tests share (built once, on one worker).
KITTI_STEREO_FRAMES = 20
#: The last of them, built again with posed depth from the left images alone.
POSED_FRAMES = 8


@pytest.fixture(scope="module")
def kitti_stereo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """The first KITTI 06 frames built with SGBM stereo depth through the command line: the
    source, the map and the command's --json summary."""
    root = _kitti_slice(tmp_path_factory.mktemp("kitti"), frames=KITTI_STEREO_FRAMES)
    out = root.parent / "k06.sfmap.h5"
    result = runner.invoke(app, ["build", str(root), "-o", str(out), "--local", "--json"])
    assert result.exit_code == 0, result.output
    return root, out, json.loads(result.stdout)


@pytest.mark.xdist_group("kitti-stereo")
def test_kitti_stereo_real_data(kitti_stereo):
    source, out, summary = kitti_stereo
    assert summary["frames_written"] == summary["frames_with_depth"] == KITTI_STEREO_FRAMES
    assert 0.4 < summary["mean_valid_depth_fraction"] <= 1.0
    assert validate(out).valid
    with open_map(out) as m:
        gt = np.loadtxt(source / "poses.txt")[10].reshape(3, 4)
        assert np.allclose(m.frame(10).t_world_cam, gt[:, 3])
        metres = m.depth(10).metres
        # The road ahead of a car-mounted camera at ~1.65 m: bottom-centre cells 3-15 m away.
        assert 2.0 < np.nanmedian(metres[-4:, 60:90]) < 15.0


def test_an_enu_origin_on_a_y_down_world_is_warned_about(tmp_path):
    source = shared_data("kitti", "seq06_frames000-050_stereo")
    # the warning reads poses only: no stereo depth (40 s of the suite) is needed for it
    result = runner.invoke(app, ["build", str(source), "-o", str(tmp_path / "k06.sfmap.h5"),
                                 "--origin", "48.98,8.39,115", "--depth", "none", "--json"])
    assert result.exit_code == 0, result.output
    warnings = json.loads(result.stdout)["warnings"]
    assert any("90 degrees from the datum's up" in w and "--local" in w for w in warnings)
    local = build(source, tmp_path / "local.sfmap.h5", datum=Datum.local(), depth="none")
    assert not any("datum's up" in w for w in local.warnings)


def test_kitti_mono_with_timestamped_gt_real_data(tmp_path):
    source = shared_data("kitti", "seq07_frames000-159")
    poses = shared_data("kitti", "groundtruth_poses_with_timestamps", "07.txt")
    summary = build(source, tmp_path / "k07.sfmap.zip", datum=Datum.local(),
                    importer_options={"poses": poses})
    assert summary.frames_written == 160 and summary.frames_with_depth == 0
    from sfmap_tools.curate.stats import coverage
    with open_map(tmp_path / "k07.sfmap.zip") as m:
        assert abs(coverage(m).road_length_m - 90.6) < 3.0  # README: GT path length 90.6 m
        assert m.frames.timestamp_ns[1] == round(1.038752e-01 * 1e9)


def test_tum_fr2_desk_real_data(tmp_path):
    source = shared_data("tum_fr2_desk")
    summary = build(source, tmp_path / "tum.sfmap.h5", datum=Datum.local())
    assert summary.frames_written == 50 and summary.frames_with_depth == 50
    assert validate(tmp_path / "tum.sfmap.h5").valid
    with open_map(tmp_path / "tum.sfmap.h5") as m:
        assert m.cameras["rgb"].model == "FULL_OPENCV"
        medians = [np.nanmedian(m.depth(i).metres) for i in (0, 25, 49)]
        assert all(0.5 < d < 4.0 for d in medians)  # a desk scene seen from about 1-2 m


def test_build_cli_refuses_missing_datum_choice_and_existing_output(tmp_path):
    source = _write_kitti(tmp_path / "seq")
    target = str(tmp_path / "a.sfmap.h5")
    assert runner.invoke(app, ["build", str(source), "-o", target]).exit_code == 2
    ok = runner.invoke(app, ["build", str(source), "-o", target, "--local"])
    assert ok.exit_code == 0 and "written 3" in ok.output
    again = runner.invoke(app, ["build", str(source), "-o", target, "--local"])
    assert again.exit_code == 2
    missing = runner.invoke(app, ["build", str(tmp_path / "nope"), "-o",
                                  str(tmp_path / "b.sfmap.h5"), "--local", "--format", "kitti"])
    assert missing.exit_code == 2 and "not found" in missing.output


def _kitti_slice(tmp_path: Path, frames: int = 12, first: int = 0) -> Path:
    """Frames first..first+frames-1 of the KITTI 06 stereo sample (links, not copies)."""
    source = shared_data("kitti", "seq06_frames000-050_stereo")
    root = tmp_path / "k06"
    for side in ("image_l", "image_r"):
        (root / side).mkdir(parents=True)
        for image in sorted((source / side).glob("*.png"))[first:first + frames]:
            (root / side / image.name).symlink_to(image.resolve())
    (root / "calib.txt").write_text((source / "calib.txt").read_text())
    poses = (source / "poses.txt").read_text().splitlines()[:first + frames]
    (root / "poses.txt").write_text("\n".join(poses) + "\n")
    return root


@pytest.mark.xdist_group("kitti-stereo")
def test_posed_depth_on_real_kitti_agrees_with_stereo(kitti_stereo, tmp_path):
    import warnings

    root = _kitti_slice(tmp_path, frames=POSED_FRAMES, first=KITTI_STEREO_FRAMES - POSED_FRAMES)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        summary = build(root, tmp_path / "posed.sfmap.h5", datum=Datum.local(), depth="posed",
                        importer_options={"depth": "none"})
    assert summary.frames_with_depth == POSED_FRAMES
    errors, valid = [], []
    with open_map(tmp_path / "posed.sfmap.h5") as posed, open_map(kitti_stereo[1]) as stereo:
        rows = {fid: i for i, fid in enumerate(stereo.frames.frame_id)}
        for i in range(POSED_FRAMES):  # the same frames of the stereo map
            a, b = posed.depth(i), stereo.depth(rows[posed.frames.frame_id[i]])
            both = a.valid & b.valid
            valid.append(a.valid.mean())
            errors.append(np.abs(a.metres[both] - b.metres[both]) / b.metres[both])
    error = np.concatenate(errors)
    # benchmarks/posed_depth_bench.py, all 51 frames: 55 % of cells, 2.5 % median error
    assert np.mean(valid) > 0.35 and error.size > 20000
    assert np.median(error) < 0.05 and np.mean(error > 0.2) < 0.1


def test_depth_none_drops_depth_for_any_importer(tmp_path):
    root = _kitti_slice(tmp_path, frames=3)
    summary = build(root, tmp_path / "n.sfmap.h5", datum=Datum.local(), depth="none")
    assert summary.frames_with_depth == 0 and summary.without_depth == {"source has no depth": 3}
