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


def _kitti_truth_rows(poses: np.ndarray, forward_m: float) -> str:
    """A results CSV whose positions are the truth moved ``forward_m`` along each camera's
    optical axis (KITTI's z: horizontal, which the x-y plane leaves out)."""
    lines = ["image,timestamp_ns,status,t_x,t_y,t_z,q_w,q_x,q_y,q_z,heading_deg"]
    from sfmap_format.pose import pose_parts

    for i, T in enumerate(poses):
        t, q = pose_parts(T)
        t = t + forward_m * T[:3, 2]
        lines.append(f"{i:06d}.png,{i * 10**8},ok,{t[0]},{t[1]},{t[2]},"
                     f"{q[0]},{q[1]},{q[2]},{q[3]},")
    return "\n".join(lines) + "\n"


def test_eval_of_a_local_kitti_map_measures_in_its_ground_plane(tmp_path: Path):
    from sfmap_tools.importers.kitti import kitti_pose_rows

    gt = shared_data("kitti", "seq06_frames000-050_stereo", "poses.txt")
    poses = kitti_pose_rows(gt)
    results = tmp_path / "results.csv"
    results.write_text(_kitti_truth_rows(poses, 0.2))
    # No --gt-times: KITTI rows are timed at 10 Hz (with a warning), matched by frame name.
    out = runner.invoke(app, ["eval", str(results), "--gt", str(gt), "--gt-format", "kitti",
                              "--match-by", "name", "--json"])
    assert out.exit_code == 0, out.output
    metrics = json.loads(out.stdout)[str(results)]
    assert metrics["matched"] == len(poses)
    assert metrics["median_m"] == pytest.approx(0.2, abs=1e-4)  # the x-y plane gave ~0
    assert "cameras" in metrics["horizontal_plane"]["source"]
    np.testing.assert_allclose(metrics["horizontal_plane"]["up"], [0, -1, 0], atol=0.05)
    assert metrics["heading_median_deg"] == pytest.approx(0.0, abs=1e-6)
    assert "10 Hz" in out.stderr
    by_time = runner.invoke(app, ["eval", str(results), "--gt", str(gt.parent), "--gt-format",
                                  "kitti", "--json"])  # a sequence folder works too
    assert by_time.exit_code == 0, by_time.output
    assert json.loads(by_time.stdout)[str(results)]["matched"] == len(poses)
    missing = runner.invoke(app, ["eval", str(results), "--gt", str(tmp_path), "--gt-format",
                                  "kitti"])
    assert missing.exit_code == 1 and "poses.txt or poses/XX.txt" in missing.output


def test_numbered_query_frames_are_timed_by_times_txt_or_10_hz(tmp_path: Path):
    from sfmap_tools.cli.localize import query_images

    seq = shared_data("kitti", "seq07_frames000-159")
    rows, warnings = query_images(seq / "image_0")
    times = np.loadtxt(seq / "times.txt")
    assert not warnings
    assert rows[1][0] == pytest.approx(times[1])  # 000001.png: 0.1036 s, not 1.0 s
    folder = tmp_path / "image_0"
    folder.mkdir()
    for name in ("000000.png", "000001.png", "000002.png"):
        (folder / name).write_bytes((seq / "image_0" / name).read_bytes())
    rows, warnings = query_images(folder)
    assert [t for t, _ in rows] == pytest.approx([0.0, 0.1, 0.2])
    assert warnings and "10 Hz" in warnings[0]


def test_info_says_the_scale_of_an_sfm_map_is_unknown(tmp_path: Path):
    source = shared_data("kapture_samples", "maupertuis", "kapture")
    out = tmp_path / "m.sfmap.h5"
    assert runner.invoke(app, ["build", str(source), "-o", str(out), "--local"]).exit_code == 0
    info = runner.invoke(app, ["info", str(out), "--json"])
    summary = json.loads(info.stdout)
    assert summary["scale"] == "unknown" and summary["datum"] == {"kind": "local"}
    assert summary["mb_per_km"] is None and summary["road_length_m"] is None
    assert summary["road_length_map_units"] > 0
    assert "scale unknown" in runner.invoke(app, ["info", str(out)]).output
    kitti = tmp_path / "k.sfmap.h5"
    seq = shared_data("kitti", "seq06_frames000-050_stereo")
    assert runner.invoke(app, ["build", str(seq), "-o", str(kitti), "--local",
                               "--depth", "none"]).exit_code == 0
    metric = json.loads(runner.invoke(app, ["info", str(kitti), "--json"]).stdout)
    assert metric["datum"] == {"kind": "local", "scale": "metric"}
    assert metric["mb_per_km"] > 0


def test_describe_says_when_the_map_cannot_give_the_dimensions_asked(tmp_path: Path):
    from .conftest import write_test_map

    source = write_test_map(tmp_path / "six.sfmap.h5", frames=6, descriptors=False)
    out = tmp_path / "d.sfmap.h5"
    result = runner.invoke(app, ["describe", str(source), "-o", str(out), "--dim", "128",
                                 "--clusters", "4"])
    assert result.exit_code == 0, result.output
    assert "asked for 128-D" in result.output and "5-D" in result.output


def test_kapture_nanosecond_timestamps_stay_exact(tmp_path: Path):
    source = shared_data("kapture_samples", "t265", "ros_kapture")
    out = tmp_path / "t.sfmap.h5"
    assert runner.invoke(app, ["build", str(source), "-o", str(out), "--local"]).exit_code == 0
    records = (source / "sensors" / "records_camera.txt").read_text().splitlines()
    stamps = sorted({int(line.split(",")[0]) for line in records if line[:1].isdigit()})
    with open_map(out) as m:
        stored = sorted(set(int(t) for t in m.frames.timestamp_ns))
    assert stored == stamps  # 1553180224360915899 was stored 325 ns off through float64
    assert 1553180224360915899 in stored


def test_time_text_parsed_to_exact_nanoseconds():
    from sfmap_tools.common.timeconv import parse_time_ns
    from sfmap_tools.importers.kapture import units_to_ns

    assert parse_time_ns("1553180224360915899") == 1553180224360915899
    assert parse_time_ns("1.5e9") == 1_500_000_000
    assert units_to_ns(1553180224360915899, 1e-9) == 1553180224360915899
    assert units_to_ns(1553180224360915, 1e-6) == 1553180224360915000
    with pytest.raises(ValueError):
        parse_time_ns("1e30")


def test_outputs_in_missing_folders_are_created_and_help_names_the_time_rule(tmp_path: Path):
    source = Path(__file__).resolve().parents[1] / "spec/conformance/valid/minimal.sfmap.zip"
    out = tmp_path / "a" / "b" / "m.sfmap.h5"
    assert runner.invoke(app, ["convert", str(source), str(out)]).exit_code == 0
    assert out.is_file()
    csv = tmp_path / "c" / "frames.csv"
    assert runner.invoke(app, ["frames", str(source), "--csv", "-o", str(csv)]).exit_code == 0
    (tmp_path / "file").write_text("x")
    blocked = runner.invoke(app, ["convert", str(source), str(tmp_path / "file" / "m.h5")])
    assert blocked.exit_code == 1 and "error:" in blocked.output  # a file in the way
    assert "not a folder" in blocked.output and "Traceback" not in blocked.output
    text = runner.invoke(app, ["localize", "--help"]).output
    assert "--help of times" not in text and "times.txt" in text


def test_infinite_or_huge_times_are_one_error_naming_the_source(tmp_path: Path):
    import shutil

    seq = shared_data("kitti", "seq06_frames000-050_stereo")
    source = tmp_path / "seq"
    shutil.copytree(seq, source)
    (source / "times.txt").write_text("\n".join(["inf"] + ["0.1"] * 50) + "\n")
    result = runner.invoke(app, ["build", str(source), "-o", str(tmp_path / "k.sfmap.h5"),
                                 "--local", "--depth", "none"])
    assert result.exit_code == 1, result.output
    assert "not a finite time" in result.output and str(source) in result.output
    from sfmap_tools.georef.gnss import GnssReadError, read_fixes

    fixes = tmp_path / "fixes.csv"
    fixes.write_text("time_s,lat_deg,lon_deg,height_m\n1e300,48.1,11.5,500\n0,48.1,11.5,500\n")
    with pytest.raises(GnssReadError, match="fixes.csv: fix time 1e\\+300 s is not a finite"):
        read_fixes(fixes)
