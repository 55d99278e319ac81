"""SfM and phone captures (issue 26): scale is declared, never invented; eval never pairs
silently wrong; two generic imports that both call their camera cam0 merge after a rename."""

from __future__ import annotations

import csv
import json
import re
import shutil

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from sfmap_format import open_map
from sfmap_tools.cli.app import app
from sfmap_tools.common.orientation import raw_from_turned
from sfmap_tools.common.timeconv import seconds_to_ns
from sfmap_tools.evaluate.metrics import GroundTruth, evaluate_results
from sfmap_tools.georef.fix_geometry import source_up
from sfmap_tools.synth import SynthConfig, generate
from sfmap_tools.synth.colmap import write_colmap_model

runner = CliRunner()
#: Tests sharing this module's fixtures run on one pytest-xdist worker (built once).
pytestmark = pytest.mark.xdist_group("capture-units")
#: A figure in kilometres or MB/km, which a map of unknown scale must never print.
KM = re.compile(r"\d (km|MB/km)\b")
#: EXIF tags: the Exif IFD, DateTimeOriginal, SubSecTimeOriginal, OffsetTimeOriginal.
EXIF_IFD, DATE_TIME_ORIGINAL, SUBSEC_ORIGINAL, OFFSET_ORIGINAL = 0x8769, 36867, 37521, 36881


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("units")
    generate(root / "scene", SynthConfig(length_m=40, sessions=2, width=128, height=96,
                                         rate_hz=2.0, seed=3))
    return root / "scene"


def _sfm_copy(session, out):
    """``session`` as an SfM tool would give it: no depth, no GNSS, no scale stated."""
    shutil.copytree(session, out)
    manifest = json.loads((out / "sfmap-import.json").read_text())
    for key in ("depth", "gnss"):
        manifest.pop(key)
    (out / "sfmap-import.json").write_text(json.dumps(manifest))
    return out


def test_a_source_that_states_no_scale_gives_map_units_everywhere(scene, tmp_path):
    source = _sfm_copy(scene / "session-a", tmp_path / "sfm")
    built = runner.invoke(app, ["build", str(source), "-o", str(tmp_path / "m.sfmap.h5"),
                                "--local"])
    assert built.exit_code == 0, built.output
    assert "taken as unknown" in built.output
    with open_map(tmp_path / "m.sfmap.h5") as sfmap:
        assert not sfmap.datum.is_metric
    info = runner.invoke(app, ["info", str(tmp_path / "m.sfmap.h5")])
    assert info.exit_code == 0 and "map units" in info.output and not KM.search(info.output)
    sparse = runner.invoke(app, ["sparsify", str(tmp_path / "m.sfmap.h5"), "-o",
                                 str(tmp_path / "s.sfmap.h5"), "--without-depth", "keep"])
    assert sparse.exit_code == 0, sparse.output
    assert "map units" in sparse.output and not KM.search(sparse.output)
    report = json.loads(runner.invoke(app, ["sparsify", str(tmp_path / "m.sfmap.h5"), "-o",
                                            str(tmp_path / "s2.sfmap.h5"), "--without-depth",
                                            "keep", "--json"]).output)
    assert report["mb_per_km_after"] is None and report["road_km_after"] is None
    assert report["road_map_units_after"] > 0
    # stated: the same source with "scale": "metric", or --scale metric, is metric
    stated = runner.invoke(app, ["build", str(source), "-o", str(tmp_path / "k.sfmap.h5"),
                                 "--local", "--scale", "metric"])
    assert stated.exit_code == 0 and "taken as unknown" not in stated.output
    with open_map(tmp_path / "k.sfmap.h5") as sfmap:
        assert sfmap.datum.is_metric


def test_depth_in_metres_makes_the_default_metric_and_a_contradiction_is_refused(scene,
                                                                                  tmp_path):
    built = runner.invoke(app, ["build", str(scene / "session-a"), "-o",
                                str(tmp_path / "m.sfmap.h5"), "--local"])
    assert built.exit_code == 0 and "taken as unknown" not in built.output
    with open_map(tmp_path / "m.sfmap.h5") as sfmap:
        assert sfmap.datum.is_metric
    refused = runner.invoke(app, ["build", str(scene / "session-a"), "-o",
                                  str(tmp_path / "x.sfmap.h5"), "--origin", "30,114,10",
                                  "--scale", "unknown"])
    assert refused.exit_code == 1 and "needs --local" in refused.output
    assert not (tmp_path / "x.sfmap.h5").exists()


def _results(path, names, times_s, positions, scale):
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, ["image", "timestamp_ns", "status", "t_x", "t_y",
                                         "t_z", "q_w", "q_x", "q_y", "q_z", "scale"])
        writer.writeheader()
        for name, t, p in zip(names, times_s, positions):
            writer.writerow({"image": name, "timestamp_ns": int(round(t * 1e9)), "status": "ok",
                             "t_x": p[0], "t_y": p[1], "t_z": p[2], "q_w": 1, "q_x": 0,
                             "q_y": 0, "q_z": 0, "scale": scale})
    return path


def _tum(path, times_s, positions):
    path.write_text("".join(f"{t:.6f} {p[0]} {p[1]} {p[2]} 0 0 0 1\n"
                            for t, p in zip(times_s, positions)))
    return path


def test_eval_on_a_scale_unknown_map_speaks_map_units_unless_told_the_unit(tmp_path):
    truth = np.column_stack([np.arange(8) * 1.0, np.zeros(8), np.zeros(8)])
    times = np.arange(8) * 0.1
    estimate = truth + [0.3, 0, 0]
    gt = _tum(tmp_path / "gt.txt", times, truth)
    table = _results(tmp_path / "r.csv", [f"{i:06d}.jpg" for i in range(8)], times, estimate,
                     "unknown")
    result = runner.invoke(app, ["eval", str(table), "--gt", str(gt), "--up", "0,0,1"])
    assert result.exit_code == 0, result.output
    assert "map units" in result.output and "<0.5u" in result.output
    assert "<0.5m" not in result.output and "RMSE<5m" not in result.output
    metrics = json.loads(runner.invoke(app, ["eval", str(table), "--gt", str(gt), "--up",
                                             "0,0,1", "--json"]).output)[str(table)]
    assert metrics["unit"] == "map units" and metrics["median_u"] == pytest.approx(0.3)
    assert metrics["availability"]["0.5u"] == 1.0
    told = json.loads(runner.invoke(app, ["eval", str(table), "--gt", str(gt), "--up", "0,0,1",
                                          "--unit-m", "4", "--json"]).output)[str(table)]
    assert told["unit"] == "m" and told["median_m"] == pytest.approx(1.2)
    assert told["availability"]["0.5m"] == 0.0 and told["availability"]["5m"] == 1.0
    metric = _results(tmp_path / "k.csv", [f"{i:06d}.jpg" for i in range(8)], times, estimate,
                      "metric")
    assert "<0.5m" in runner.invoke(app, ["eval", str(metric), "--gt", str(gt), "--up",
                                          "0,0,1"]).output


def test_eval_pairs_by_name_when_name_order_times_pair_other_frames():
    """Truth of 10 frames and results of every other one, both timed by name order at 10 Hz:
    by time, result 000002 (the second row, 0.1 s) would meet truth 000001."""
    names = [f"{i:06d}.jpg" for i in range(10)]
    T = np.tile(np.eye(4), (10, 1, 1))
    T[:, 0, 3] = np.arange(10) * 2.0
    truth = GroundTruth(np.arange(10) * 0.1, T, tuple(names))
    rows = [{"image": names[i], "timestamp_ns": str(k * 10**8), "status": "ok",
             "t_x": str(2.0 * i + 0.01), "t_y": "0", "t_z": "0"}
            for k, i in enumerate(range(0, 10, 2))]
    by_time = evaluate_results(rows, truth, match_by="time", up=(0, 0, 1))
    assert by_time["median_m"] > 1 and "disagree on 4 of 5 rows" in by_time["pairing_warning"]
    auto = evaluate_results(rows, truth, up=(0, 0, 1))
    assert auto["paired_by"] == "name" and auto["median_m"] == pytest.approx(0.01)
    assert "paired by name" in auto["pairing_warning"]
    agreeing = [dict(r, timestamp_ns=str(int(r["image"][:6]) * 10**8)) for r in rows]
    quiet = evaluate_results(agreeing, truth, up=(0, 0, 1))
    assert quiet["paired_by"] == "time" and quiet["pairing_warning"] is None


def test_two_imports_that_both_call_their_camera_cam0_merge_after_a_rename(scene, tmp_path):
    other = shutil.copytree(scene / "session-b", tmp_path / "b")
    card = json.loads((other / "camera.json").read_text())
    card["params"][0] *= 1.01  # another phone: another focal length, the same name
    (other / "camera.json").write_text(json.dumps(card))
    a, b = tmp_path / "a.sfmap.h5", tmp_path / "b.sfmap.h5"
    for source, out, extra in ((scene / "session-a", a, []), (other, b, [])):
        assert runner.invoke(app, ["build", str(source), "-o", str(out), "--local",
                                   *extra]).exit_code == 0
    clash = runner.invoke(app, ["merge", str(a), str(b), "-o", str(tmp_path / "m.sfmap.h5")])
    assert clash.exit_code != 0 and "cam0" in clash.output and "--camera-id" in clash.output
    assert runner.invoke(app, ["build", str(other), "-o", str(b), "--local", "--overwrite",
                               "--camera-id", "phone-b"]).exit_code == 0
    merged = runner.invoke(app, ["merge", str(a), str(b), "-o", str(tmp_path / "m.sfmap.h5")])
    assert merged.exit_code == 0, merged.output
    with open_map(tmp_path / "m.sfmap.h5") as sfmap:
        assert {"cam0", "phone-b"} <= set(sfmap.cameras)
        assert set(sfmap.frames.camera_id) == {"cam0", "phone-b"}


def test_decimal_seconds_become_the_nanoseconds_the_file_wrote(scene, tmp_path):
    rng = np.random.default_rng(0)
    for seconds, fraction in zip(rng.integers(10**9, 2 * 10**9, 200), rng.integers(0, 1000, 200)):
        text = f"{seconds}.{fraction:03d}"
        expected = int(seconds) * 10**9 + int(fraction) * 10**6
        assert seconds_to_ns(float(text)) == seconds_to_ns(text) == expected
    assert seconds_to_ns("1553180224.360915899") == 1553180224360915899
    source = shutil.copytree(scene / "session-a", tmp_path / "a")
    listing = (source / "images.txt").read_text().splitlines()
    first = listing[0].split()
    (source / "images.txt").write_text("\n".join(
        [f"{first[0].split('.')[0]}.618 {first[1]}", *listing[1:]]) + "\n")
    manifest = json.loads((source / "sfmap-import.json").read_text())
    manifest["tolerance_s"] = 0.7
    (source / "sfmap-import.json").write_text(json.dumps(manifest))
    assert runner.invoke(app, ["build", str(source), "-o", str(tmp_path / "m.sfmap.h5"),
                               "--local"]).exit_code == 0
    with open_map(tmp_path / "m.sfmap.h5") as sfmap:
        stamp = int(sfmap.frames.timestamp_ns[0])
    assert stamp == int(first[0].split(".")[0]) * 10**9 + 618 * 10**6


def _stamp_photos(folder, offset: str | None, skip: int | None = None):
    """Each photo of ``folder`` rewritten (a new file: the model's images are hard links)
    with an EXIF capture time k seconds after noon, 250 ms, and ``offset`` when given."""
    for k, path in enumerate(sorted(folder.iterdir())):
        image = Image.open(path)
        image.load()
        exif = image.getexif()
        if k != skip:
            ifd = exif.get_ifd(EXIF_IFD)
            ifd[DATE_TIME_ORIGINAL] = f"2026:06:01 12:00:{k:02d}"
            ifd[SUBSEC_ORIGINAL] = "250"
            if offset:
                ifd[OFFSET_ORIGINAL] = offset
        path.unlink()
        image.save(path, exif=exif.tobytes(), quality=95)


@pytest.mark.parametrize("offset", ["+02:00", None])
def test_colmap_frames_take_their_photos_capture_times(scene, tmp_path, offset):
    source = write_colmap_model(scene / "session-a", tmp_path / "colmap", points=40)
    _stamp_photos(source / "images", offset)
    result = runner.invoke(app, ["build", str(source), "-o", str(tmp_path / "m.sfmap.h5"),
                                 "--local", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    noon = 1780315200 * 10**9 - (7200 * 10**9 if offset else 0)  # 2026-06-01 12:00 (+02:00)
    with open_map(tmp_path / "m.sfmap.h5") as sfmap:
        times = np.sort(sfmap.frames.timestamp_ns.astype(np.int64))
        system = sfmap.sessions[str(sfmap.frames.session_id[0])].time_system
    assert times[0] == noon + 250_000_000
    assert np.all(np.diff(times) == 10**9)
    assert system == ("UTC" if offset else "unknown")
    assert any("camera's clock" in w for w in summary["warnings"]) == (offset is None)
    assert not any("name order" in w for w in summary["warnings"])


def test_colmap_photos_without_a_time_each_fall_back_to_name_order(scene, tmp_path):
    source = write_colmap_model(scene / "session-a", tmp_path / "colmap", points=40)
    _stamp_photos(source / "images", "+00:00", skip=3)
    summary = json.loads(runner.invoke(app, ["build", str(source), "-o",
                                             str(tmp_path / "m.sfmap.h5"), "--local",
                                             "--json"]).output)
    assert any("1 of 11 images have no EXIF capture time" in w and "name order" in w
               for w in summary["warnings"])


def _ring(pitch_deg: float, roll_quarter_turns: int = 0) -> np.ndarray:
    """Twelve cameras on a level ring (world z up) looking at its centre, pitched down by
    ``pitch_deg`` and rolled by quarter turns about their axis (portrait when odd)."""
    poses = []
    for angle in np.radians(np.arange(12) * 30.0):
        centre = np.array([4 * np.cos(angle), 4 * np.sin(angle), 1.5])
        forward = -centre * [1, 1, 0] / 4
        pitch = np.radians(pitch_deg)
        forward = np.cos(pitch) * forward + np.sin(pitch) * np.array([0, 0, -1.0])
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([right, down, forward]) @ raw_from_turned(
            roll_quarter_turns).T
        T[:3, 3] = centre
        poses.append(T)
    return np.stack(poses)


def test_up_comes_from_the_cameras_and_a_disagreeing_plane_is_reported():
    level, _ = source_up(_ring(10.0))
    assert np.allclose(level, [0, 0, 1], atol=0.2)
    _, said = source_up(_ring(10.0))
    assert "warning" not in said
    # every photo portrait and stored upright: the displayed up is still the camera's -y
    portrait, said = source_up(_ring(10.0, roll_quarter_turns=1) @ _turn(1))
    assert np.allclose(portrait, [0, 0, 1], atol=0.2) and "warning" not in said
    # cameras rolled with untold portrait pixels: their -y lies in the ring's plane
    rolled, said = source_up(_ring(10.0, roll_quarter_turns=1))
    assert abs(rolled @ [0, 0, 1]) > 0.9 and "principal plane" in said
    steep, said = source_up(_ring(60.0))  # cameras disagree: the ring's plane decides
    assert np.allclose(steep, [0, 0, 1], atol=0.05) and "principal plane" in said
    slope = _ring(10.0)
    slope[:, 2, 3] += slope[:, 0, 3]  # level cameras on a ring climbing at 45 degrees
    up, said = source_up(slope)
    assert np.allclose(up, [0, 0, 1], atol=0.2)
    assert "warning: 45 degrees from the normal of the camera centres' plane" in said


def _turn(turns: int) -> np.ndarray:
    turn = np.eye(4)
    turn[:3, :3] = raw_from_turned(turns)
    return turn
