"""ORB-SLAM keyframe trajectories with their images (issue 28): the real ORB-SLAM3 run on a
TUM-layout sequence imports its keyframes with camera-to-world poses (the robot drives along
its camera's +Z on a floor), refuses the settings file made for another image size, and the same
run laid out as EuRoC (nanosecond times, ``mav0/cam0``, ``sensor.yaml``) gives the same map."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import Datum, open_map
from sfmap_tools.build import build
from sfmap_tools.cli.app import app
from sfmap_tools.common.textio import read_table
from sfmap_tools.importers import SourceError, detect_format

from .conftest import SHARED_DATA

SAMPLE = SHARED_DATA / "formats" / "slam_trajectory" / "orbslam3_tum_mono"
needs_sample = pytest.mark.skipif(not SAMPLE.is_dir(),
                                  reason=f"{SAMPLE}: the real sample is absent")
#: TUM1.yaml, the settings the source's README runs mono_tum with (picam.yaml is EuRoC's).
TUM1 = {"model": "OPENCV", "width": 640, "height": 480,
        "params": [517.306408, 516.469215, 318.643040, 255.313989, 0.262383, -0.953104,
                   -0.005358, 0.002628]}


@pytest.fixture
def camera_file(tmp_path: Path) -> Path:
    path = tmp_path / "tum1.json"
    path.write_text(json.dumps(TUM1))
    return path


@needs_sample
def test_the_real_run_imports_its_keyframes_driving_forward(tmp_path, camera_file):
    assert detect_format(SAMPLE) == "orbslam"
    with pytest.raises(SourceError, match="picam.yaml: the camera is for 752x480 images"):
        build(SAMPLE, tmp_path / "refused.sfmap.h5", datum=Datum.local())
    summary = build(SAMPLE, tmp_path / "o.sfmap.h5", datum=Datum.local(),
                    importer_options={"camera_file": camera_file})
    # 74 keyframes, the 20 whose image the sample keeps
    assert (summary.frames_read, summary.frames_written) == (74, 20)
    assert summary.dropped == {"image missing (listed in rgb.txt)": 54}
    assert any("does not state its unit" in w for w in summary.warnings)  # monocular
    with open_map(tmp_path / "o.sfmap.h5") as sfmap:
        assert not sfmap.datum.is_metric
        assert sfmap.frames.frame_id[0] == "img0292"
        assert int(sfmap.frames.timestamp_ns[0]) == 11_640_000_000
        T = sfmap.frames.T_world_cam
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-7)  # where the map was initialised
    steps = np.diff(T[:, :3, 3], axis=0)
    moving = np.linalg.norm(steps, axis=1) > 1e-3
    forward = np.sum(steps[moving] * T[:-1][moving, :3, 2], axis=1) / np.linalg.norm(
        steps[moving], axis=1)
    assert np.median(forward) > 0.8  # the camera moves along its own +Z
    # the floor: the cameras' y axes (down) agree, and the path is flat along them
    assert np.linalg.norm(T[:, :3, 1].mean(axis=0)) > 0.99


def _as_euroc(out: Path) -> Path:
    """The sample laid out as EuRoC: mav0/cam0/data/<ns>.png, data.csv, sensor.yaml, and
    the trajectory with nanosecond times (as ORB-SLAM3's EuRoC examples save it)."""
    listed = {name: seconds for _, (seconds, name) in
              read_table(SAMPLE / "data" / "dataset" / "rgb.txt")}
    data = out / "mav0" / "cam0" / "data"
    data.mkdir(parents=True)
    rows = ["#timestamp [ns],filename"]
    for image in sorted((SAMPLE / "data" / "dataset" / "rgb").glob("*.png")):
        ns = round(float(listed[f"rgb/{image.name}"]) * 1e9) + 1_400_000_000 * 10**9 + 123
        shutil.copy(image, data / f"{ns}.png")
        rows.append(f"{ns},{ns}.png")
    (data.parent / "data.csv").write_text("\n".join(rows) + "\n")
    fx, fy, cx, cy, k1, k2, p1, p2 = TUM1["params"]
    (data.parent / "sensor.yaml").write_text(
        "sensor_type: camera\ncamera_model: pinhole\n"
        f"intrinsics: [{fx}, {fy}, {cx}, {cy}]\ndistortion_model: radial-tangential\n"
        f"distortion_coefficients: [{k1}, {k2}, {p1}, {p2}]\nresolution: [640, 480]\n")
    lines = []
    for _, fields in read_table(SAMPLE / "KeyFrameTrajectory.txt"):
        ns = round(float(fields[0]) * 1e9) + 1_400_000_000 * 10**9 + 123  # off the float grid
        lines.append(" ".join([f"{float(ns):.6f}", *fields[1:]]))
    (out / "CameraTrajectory.txt").write_text("\n".join(lines) + "\n")
    return out


@needs_sample
def test_the_same_run_as_euroc_gives_the_same_poses_at_utc_times(tmp_path, camera_file):
    build(SAMPLE, tmp_path / "tum.sfmap.h5", datum=Datum.local(),
          importer_options={"camera_file": camera_file})
    source = _as_euroc(tmp_path / "euroc")
    assert detect_format(source) == "orbslam"
    result = CliRunner().invoke(app, ["build", str(source), "-o", str(tmp_path / "e.sfmap.h5"),
                                      "--local", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["frames_written"] == 20
    with open_map(tmp_path / "tum.sfmap.h5") as a, open_map(tmp_path / "e.sfmap.h5") as b:
        np.testing.assert_allclose(a.frames.T_world_cam, b.frames.T_world_cam, atol=1e-9)
        assert b.cameras["cam0"].model == "OPENCV"
        np.testing.assert_allclose(b.cameras["cam0"].params, TUM1["params"])
        assert b.sessions[str(b.frames.session_id[0])].time_system == "UTC"
        # the image list's exact nanoseconds, not the trajectory's float ones
        assert int(b.frames.timestamp_ns[0]) == 1_400_000_011_640_000_123


def test_two_image_lists_or_none_are_refused_by_name(tmp_path):
    source = tmp_path / "run"
    (source / "a").mkdir(parents=True)
    (source / "b").mkdir()
    (source / "KeyFrameTrajectory.txt").write_text("0.0 0 0 0 0 0 0 1\n")
    with pytest.raises(SourceError, match="no image list"):
        build(source, tmp_path / "x.sfmap.h5", datum=Datum.local())
    for folder in ("a", "b"):
        (source / folder / "rgb.txt").write_text("0.0 x.png\n")
    with pytest.raises(SourceError, match="several image lists"):
        build(source, tmp_path / "x.sfmap.h5", datum=Datum.local())
    # an image list with no rows (only its TUM header, as a damaged copy has it) is named,
    # not an IndexError from pairing the poses with nothing
    shutil.rmtree(source / "b")
    (source / "a" / "rgb.txt").write_text("# timestamp filename\n")
    with pytest.raises(SourceError, match=r"rgb\.txt: no images listed"):
        build(source, tmp_path / "x.sfmap.h5", datum=Datum.local())
