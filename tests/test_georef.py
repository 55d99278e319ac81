"""GNSS fix readers and geo-referencing: known answers, real 4Seasons and OpenSfM data, CLI."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from sfmap_format import open_map, validate
from sfmap_format.geodesy import enu2geodetic, geodetic2enu
from sfmap_format.pose import pose_matrix, quat_xyzw_to_wxyz
from sfmap_tools.cli.app import app
from sfmap_tools.georef.estimate import GeorefError, estimate_georef, fit_similarity
from sfmap_tools.georef.gnss import GnssFixes, GnssReadError, fixes_from_exif, read_fixes

from .conftest import shared_data

runner = CliRunner()
ORIGIN = (48.1, 11.6, 520.0)
FOURSEASONS = ("gnss_trajectories", "4seasons_recording_2020-10-07_14-47-51")


def _curvy_trajectory(n: int = 300, seed: int = 0) -> np.ndarray:
    """Camera-to-world poses along a 2-D curve, camera looking along the motion."""
    s = np.linspace(0, 600, n)
    heading = 0.004 * s + 0.6 * np.sin(s / 90)
    xy = np.column_stack([np.cumsum(np.cos(heading)), np.cumsum(np.sin(heading))]) * 2.0
    T = np.tile(np.eye(4), (n, 1, 1))
    forward = np.column_stack([np.cos(heading), np.sin(heading), np.zeros(n)])
    right = np.column_stack([np.sin(heading), -np.cos(heading), np.zeros(n)])
    T[:, :3, :3] = np.stack([right, np.tile([0, 0, -1.0], (n, 1)), forward], axis=2)
    T[:, :3, 3] = np.column_stack([xy, 0.3 * np.sin(s / 50)])
    return T


def _fixes_of(enu: np.ndarray, times_ns: np.ndarray, sigma: float = 0.5) -> GnssFixes:
    lat, lon, h = enu2geodetic(enu, *ORIGIN)
    n = len(enu)
    return GnssFixes.from_columns(times_ns, lat, lon, h, np.full(n, sigma), np.full(n, sigma))


def test_fit_similarity_recovers_a_known_transform_exactly():
    rng = np.random.default_rng(1)
    source = rng.normal(size=(50, 3)) * 20
    R = Rotation.from_euler("zyx", [70, 5, -3], degrees=True).as_matrix()
    target = 0.8 * source @ R.T + [10, -4, 2]
    sim = fit_similarity(source, target)
    assert sim.scale == pytest.approx(0.8, rel=1e-9)
    np.testing.assert_allclose(sim.rotation, R, atol=1e-9)
    np.testing.assert_allclose(sim.apply_points(source), target, atol=1e-8)
    with pytest.raises(GeorefError, match="collinear"):
        fit_similarity(np.outer(np.arange(10.0), [1, 2, 3]), np.outer(np.arange(10.0), [3, 2, 1]))


def test_georef_rejects_outliers_and_recovers_scale_rotation_and_lever_arm():
    rng = np.random.default_rng(2)
    truth = _curvy_trajectory()
    times = np.arange(len(truth), dtype=np.int64) * 200_000_000
    lever = np.array([0.0, -1.2, 0.5])  # antenna above and ahead of the camera
    antenna = truth[:, :3, 3] + np.einsum("nij,j->ni", truth[:, :3, :3], lever)
    noisy = antenna + rng.normal(0, 0.3, antenna.shape)
    outliers = rng.choice(len(truth), 15, replace=False)
    noisy[outliers] += rng.normal(0, 1, (15, 3)) / 1.0 * 40
    # The SLAM trajectory: the truth in another frame and scale.
    R = Rotation.from_euler("zyx", [-120, 2, 1], degrees=True).as_matrix()
    slam = truth.copy()
    slam[:, :3, :3] = R.T @ truth[:, :3, :3]
    slam[:, :3, 3] = (truth[:, :3, 3] - [50, 20, 3]) @ R / 1.25
    fixes = _fixes_of(noisy, times, sigma=0.3)
    result = estimate_georef(slam, times, fixes, origin=ORIGIN, lever_arm=lever / 1.25)
    assert result.similarity.scale == pytest.approx(1.25, rel=5e-3)
    angle = Rotation.from_matrix(result.similarity.rotation.T @ R).magnitude()
    assert np.degrees(angle) < 0.3
    assert result.fixes_rejected >= 13  # the 40 m outliers, few good fixes
    assert result.fixes_rejected <= 25
    assert result.rmse_m < 0.7
    moved = result.apply(slam)
    assert np.abs(moved[:, :3, 3] - truth[:, :3, 3]).max() < 0.5
    without_lever = estimate_georef(slam, times, fixes, origin=ORIGIN)
    assert without_lever.rmse_m > result.rmse_m


def test_pose_graph_removes_drift_a_similarity_cannot():
    rng = np.random.default_rng(3)
    truth = _curvy_trajectory(400)
    times = np.arange(len(truth), dtype=np.int64) * 200_000_000
    # Odometry with a yaw drift: relative motions rotated a little more at every step.
    rel = np.linalg.inv(truth[:-1]) @ truth[1:]
    drift = Rotation.from_euler("y", 0.05, degrees=True).as_matrix()  # camera y = down: yaw
    odo = [np.eye(4)]
    for motion in rel:
        step = motion.copy()
        step[:3, :3] = drift @ step[:3, :3]
        odo.append(odo[-1] @ step)
    fixes = _fixes_of(truth[:, :3, 3] + rng.normal(0, 0.5, (len(truth), 3)), times)
    plain = estimate_georef(np.array(odo), times, fixes, origin=ORIGIN)
    refined = estimate_georef(np.array(odo), times, fixes, origin=ORIGIN, pose_graph=True)
    err_plain = np.linalg.norm(plain.apply(np.array(odo))[:, :3, 3] - truth[:, :3, 3], axis=1)
    err_graph = np.linalg.norm(refined.apply(np.array(odo))[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert np.sqrt((err_plain ** 2).mean()) > 3.0
    assert np.sqrt((err_graph ** 2).mean()) < 0.6
    assert refined.rmse_refined_m < plain.rmse_m


def test_georef_refuses_fixes_off_the_trajectory_clock():
    truth = _curvy_trajectory(50)
    times = np.arange(50, dtype=np.int64) * 10**9
    fixes = _fixes_of(truth[:, :3, 3], times + 3600 * 10**9)
    with pytest.raises(GeorefError, match="time-offset"):
        estimate_georef(truth, times, fixes)
    assert estimate_georef(truth, times, fixes, time_offset_s=3600).rmse_m < 1e-6


def test_read_csv_and_nmea_fixes(tmp_path):
    csv_path = tmp_path / "fixes.csv"
    csv_path.write_text("time_s,lat_deg,lon_deg,height_m,sigma_h_m\n"
                        "100.5,48.1,11.6,520.0,0.4\n101.5,48.1001,11.6002,521.0,0.5\n")
    fixes = read_fixes(csv_path)
    assert fixes.time_ns.tolist() == [100_500_000_000, 101_500_000_000]
    assert fixes.sigma_h_m.tolist() == [0.4, 0.5] and fixes.names is None
    (tmp_path / "bad.csv").write_text("time_s,lat_deg,lon_deg,height_m\n1,48.1,x,520\n")
    with pytest.raises(GnssReadError, match="bad.csv:2"):
        read_fixes(tmp_path / "bad.csv")
    nmea = tmp_path / "log.nmea"
    nmea.write_text(
        _nmea("GPRMC,124637.60,A,4811.7614623,N,01137.1671785,E,0.0,0.0,071020,,,D")
        + _nmea("GPGGA,124637.60,4811.7614623,N,01137.1671785,E,4,05,2.6,494.6573,M,47.5367,M,"
                "0.6,3119")
        + _nmea("GPGST,124637.60,0.045,0.202,0.107,338.663,0.192,0.124,0.320")
        + "$GPGGA,124637.70,4811.7613024,N,01137.1665137,E,5,05,2.6,494.6412,M,47.5367,M,0.7,"
          "3119*00\n")  # wrong checksum: skipped
    fixes = read_fixes(nmea)
    assert len(fixes) == 1
    assert fixes.lat_deg[0] == pytest.approx(48 + 11.7614623 / 60)
    assert fixes.height_m[0] == pytest.approx(494.6573 + 47.5367)
    assert fixes.time_ns[0] == 1602074797_600_000_000  # 2020-10-07 12:46:37.6 UTC
    assert fixes.sigma_h_m[0] == pytest.approx(np.hypot(0.192, 0.124))
    assert fixes.sigma_v_m[0] == pytest.approx(0.320)


def _nmea(body: str) -> str:
    checksum = 0
    for char in body:
        checksum ^= ord(char)
    return f"${body}*{checksum:02X}\n"


def test_real_4seasons_vio_trajectory_georeferenced_with_its_rtk_log():
    root = shared_data(*FOURSEASONS)
    fixes = read_fixes(root / "septentrio.nmea")
    assert len(fixes) == 3414 and np.all(fixes.sigma_h_m < 5)
    assert 48.19 < fixes.lat_deg.mean() < 48.20 and 11.61 < fixes.lon_deg.mean() < 11.63
    vio = np.loadtxt(root / "result.txt")[::10]
    T = pose_matrix(vio[:, 1:4], quat_xyzw_to_wxyz(vio[:, 4:8]))
    times = np.rint(vio[:, 0] * 1e9).astype(np.int64)
    result = estimate_georef(T, times, fixes, pose_graph=True)
    # VIO is metric up to a few per cent of drift: scale near 1, metres of similarity residual
    # over 2.2 km, and the pose graph brings it to the RTK level.
    assert 0.95 < result.similarity.scale < 1.01
    assert result.fixes_associated > 3000
    assert result.rmse_m < 5.0
    assert result.rmse_refined_m < 0.5
    assert result.fixes_rejected < 0.02 * result.fixes_associated


def test_real_opensfm_exif_gps_georeferences_a_trajectory_by_image_name():
    images = shared_data("opensfm_geotagged", "lund", "images")
    fixes = fixes_from_exif(sorted(images.glob("*.jpg")))
    assert len(fixes) == 29
    # The README gives the extent rounded to 1e-4 degrees.
    assert np.all((55.6981 < fixes.lat_deg) & (fixes.lat_deg < 55.6998))
    assert np.all((13.1944 < fixes.lon_deg) & (fixes.lon_deg < 13.1955))
    origin = (fixes.lat_deg[0], fixes.lon_deg[0], fixes.height_m[0])
    enu = geodetic2enu(fixes.lat_deg, fixes.lon_deg, fixes.height_m, *origin)
    # An SfM reconstruction of the walk: the GPS positions in an arbitrary frame and scale,
    # upright cameras looking north. The walk is nearly straight (57 m x 3 m RMS with 5-10 m
    # fixes), so its roll is not observable: the fit keeps the cameras' gravity.
    R = Rotation.from_euler("zyx", [33, -10, 4], degrees=True).as_matrix()
    upright = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # columns: east, down, north
    T = np.tile(np.eye(4), (29, 1, 1))
    T[:, :3, :3] = R.T @ upright
    T[:, :3, 3] = (enu - enu.mean(0)) @ R / 3.0
    result = estimate_georef(T, np.zeros(29, np.int64), fixes, names=list(fixes.names))
    assert result.fixes_associated == 29 and result.fixes_rejected == 0
    assert result.similarity.scale == pytest.approx(3.0, rel=1e-6)
    assert result.plan.fitted == ["yaw", "translation", "scale"]
    np.testing.assert_allclose(result.apply(T)[:, :3, 3], enu, atol=1e-6)
    assert result.camera_tilt_deg == pytest.approx(0.0, abs=1e-6)


def _generic_source(root: Path, n: int = 24) -> tuple[Path, np.ndarray]:
    """A generic-layout source in a local SLAM frame with GNSS fixes; returns truth (ENU)."""
    import cv2

    truth = _curvy_trajectory(n)
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    R = Rotation.from_euler("z", 75, degrees=True).as_matrix()
    lines, gnss = [], ["time_s,lat_deg,lon_deg,height_m,sigma_h_m,sigma_v_m"]
    lat, lon, h = enu2geodetic(truth[:, :3, 3] + rng.normal(0, 0.2, (n, 3)), *ORIGIN)
    for i, T in enumerate(truth):
        cv2.imwrite(str(root / "images" / f"{i:04d}.png"),
                    rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
        t = (T[:3, 3] - [10, 5, 0]) @ R
        q = Rotation.from_matrix(R.T @ T[:3, :3]).as_quat()
        lines.append(f"{i * 0.5:.3f} {' '.join(map(str, t))} {' '.join(map(str, q))}")
        gnss.append(f"{i * 0.5:.3f},{lat[i]:.9f},{lon[i]:.9f},{h[i]:.3f},0.2,0.2")
    (root / "images.txt").write_text("".join(f"{i * 0.5:.3f} images/{i:04d}.png\n"
                                             for i in range(n)))
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    (root / "gnss.csv").write_text("\n".join(gnss) + "\n")
    (root / "camera.json").write_text(json.dumps(
        {"model": "PINHOLE", "width": 64, "height": 48, "params": [50, 50, 31.5, 23.5]}))
    (root / "sfmap-import.json").write_text(json.dumps({
        "layout": "sfmap-import/1", "camera": "camera.json", "images": "images",
        "poses": {"file": "poses.txt", "format": "tum", "convention": "camera_to_world"},
        "gnss": "gnss.csv", "session": {"id": "walk", "time_system": "UTC"}}))
    return root, truth


def test_cli_georef_and_build_georef_agree_with_the_truth(tmp_path):
    source, truth = _generic_source(tmp_path / "src")
    enu_truth = truth[:, :3, 3]
    local = tmp_path / "local.sfmap.h5"
    assert runner.invoke(app, ["build", str(source), "-o", str(local), "--local"]).exit_code == 0
    geo = tmp_path / "geo.sfmap.zip"
    result = runner.invoke(app, ["georef", str(local), "--gnss", str(source / "gnss.csv"),
                                 "--origin", ",".join(map(str, ORIGIN)), "-o", str(geo),
                                 "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["fixes_associated"] == 24 and report["rmse_m"] < 0.5
    assert validate(geo).valid
    with open_map(geo) as m:
        assert m.datum.is_geodetic and m.datum.origin == pytest.approx(ORIGIN)
        assert np.abs(m.frames.t_world_cam - enu_truth).max() < 0.4
        assert m.provenance[-1].operation == "georef"
    built = tmp_path / "built.sfmap.h5"
    result = runner.invoke(app, ["build", str(source), "-o", str(built), "--georef",
                                 "--georef-origin", ",".join(map(str, ORIGIN)), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["georef"]["fixes_associated"] == 24
    with open_map(built) as m:
        assert np.abs(m.frames.t_world_cam - enu_truth).max() < 0.4


def test_cli_georef_errors_are_clear_and_write_nothing(tmp_path):
    source, _ = _generic_source(tmp_path / "src", n=6)
    local = tmp_path / "local.sfmap.h5"
    runner.invoke(app, ["build", str(source), "-o", str(local), "--local"])
    out = tmp_path / "geo.sfmap.h5"
    both = runner.invoke(app, ["georef", str(local), "-o", str(out)])
    assert both.exit_code == 2 and "exactly one of --gnss" in both.output
    late = runner.invoke(app, ["georef", str(local), "--gnss", str(source / "gnss.csv"),
                               "--time-offset", "-3600", "-o", str(out)])
    assert late.exit_code == 1 and "fall on the trajectory" in late.output
    assert "Traceback" not in late.output and not out.exists()
    no_datum = runner.invoke(app, ["build", str(source), "-o", str(out)])
    assert no_datum.exit_code == 2 and "no datum" in no_datum.output and not out.exists()
