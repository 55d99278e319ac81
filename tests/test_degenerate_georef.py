"""Degenerate GNSS geometry: refused or fitted with the source's gravity, never a wrong map.

Real cases from the kapture samples: maupertuis has four identical fixes (no scale, no
heading), berlin three nearly collinear phone fixes (roll about their line is free).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from sfmap_format import open_map, validate
from sfmap_format.geodesy import enu2geodetic
from sfmap_tools.cli.app import app
from sfmap_tools.georef.estimate import GeorefError, estimate_georef
from sfmap_tools.georef.fix_geometry import analyse_fixes, camera_tilt_deg
from sfmap_tools.georef.gnss import GnssFixes

from .conftest import shared_data, write_test_map

runner = CliRunner()
ORIGIN = (45.0, 5.0, 200.0)


def test_identical_fixes_refused_with_the_cause_and_the_way_out(tmp_path: Path):
    source = shared_data("kapture_samples", "maupertuis", "kapture")
    out = tmp_path / "m.sfmap.h5"
    result = runner.invoke(app, ["build", str(source), "-o", str(out), "--georef"])
    assert result.exit_code == 1
    assert "heading and scale cannot be fitted" in result.output
    assert "--origin" in result.output and "0.00 m" in result.output
    assert not out.exists()


def test_collinear_phone_fixes_keep_the_cameras_gravity(tmp_path: Path):
    source = shared_data("kapture_samples", "berlin", "kapture")
    out = tmp_path / "b.sfmap.h5"
    result = runner.invoke(app, ["build", str(source), "-o", str(out), "--georef", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)["georef"]
    assert report["fitted"] == ["yaw", "translation", "scale"]
    assert report["kept"] == ["roll", "pitch"]
    assert "cameras" in report["up_source"]
    assert report["warnings"] and "weak geometry" in report["warnings"][0]
    # Phone photos of a street: the cameras stay near upright (the full fit tilted them 138 deg).
    with open_map(out) as m:
        tilt = camera_tilt_deg(m.frames.T_world_cam)
    assert np.all(tilt < 30), tilt
    assert report["camera_tilt_median_deg"] < 30


def test_tilt_gate_refuses_a_fit_that_turns_the_cameras_over():
    # Upright cameras along a line, fixes on that line: a full fit is told to keep gravity
    # off (--up pointing down), so the map would end upside down.
    n = 20
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    T[:, 0, 3] = np.linspace(0, 100, n)
    lat, lon, h = enu2geodetic(T[:, :3, 3], *ORIGIN)
    fixes = GnssFixes.from_columns(np.arange(n) * 10**9, lat, lon, h, np.full(n, 0.5),
                                   np.full(n, 1.0))
    times = np.arange(n) * 10**9
    ok = estimate_georef(T, times, fixes, origin=ORIGIN)
    assert ok.plan.rotation == "yaw" and ok.camera_tilt_deg < 1e-6
    with pytest.raises(GeorefError, match="tilts the map"):
        estimate_georef(T, times, fixes, origin=ORIGIN, up=(0, 0, -1))
    flipped = estimate_georef(T, times, fixes, origin=ORIGIN, up=(0, 0, -1), max_tilt_deg=None)
    assert flipped.camera_tilt_deg > 179


def test_full_rotation_fitted_when_the_fixes_span_a_plane():
    rng = np.random.default_rng(3)
    n = 60
    angle = np.linspace(0, 1.5 * np.pi, n)
    enu = np.column_stack([80 * np.cos(angle), 50 * np.sin(angle), np.zeros(n)])
    R = Rotation.from_euler("xyz", [20, -15, 70], degrees=True).as_matrix()
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = enu @ R / 2.0  # arbitrary SLAM frame, scale 2
    lat, lon, h = enu2geodetic(enu + rng.normal(0, 0.3, enu.shape), *ORIGIN)
    fixes = GnssFixes.from_columns(np.arange(n) * 10**9, lat, lon, h, np.full(n, 0.4),
                                   np.full(n, 0.6))
    result = estimate_georef(T, np.arange(n) * 10**9, fixes, origin=ORIGIN, max_tilt_deg=None)
    assert result.plan.rotation == "full" and result.plan.kept == []
    assert result.similarity.scale == pytest.approx(2.0, rel=0.01)
    np.testing.assert_allclose(result.similarity.rotation, R, atol=0.01)


def test_fix_geometry_ratio_follows_spread_and_noise():
    line = np.column_stack([np.linspace(0, 100, 11), np.zeros(11), np.zeros(11)])
    g = analyse_fixes(line, np.full(11, 2.0), np.full(11, 3.0))
    assert g.horizontal_extent_m == pytest.approx(np.std(line[:, 0]), rel=1e-9)
    assert g.heading_ratio == pytest.approx(np.sqrt(2) / (g.horizontal_extent_m * np.sqrt(11)))
    assert g.tilt_ratio == np.inf
    same = analyse_fixes(np.zeros((4, 3)), np.full(4, 5.0), np.full(4, 5.0))
    assert same.heading_ratio == np.inf


def test_validate_warns_when_every_frame_shares_one_position(tmp_path: Path):
    path = write_test_map(tmp_path / "one.sfmap.h5", frames=3)
    assert not any(f.requirement == "POSE-4" for f in validate(path).findings)
    source = shared_data("kapture_samples", "maupertuis", "kapture")
    # The old scale-0 result: every frame at the origin.
    from sfmap_format.convert import copy_frames, writer_like
    from sfmap_tools.common.poses import moved_frame

    built = tmp_path / "m.sfmap.h5"
    assert runner.invoke(app, ["build", str(source), "-o", str(built), "--local"]).exit_code == 0
    collapsed = tmp_path / "collapsed.sfmap.h5"
    with open_map(built) as m, writer_like(m, collapsed, keep_identity=False) as writer:
        copy_frames(m, writer, edit=lambda i, f: moved_frame(f, np.eye(4)))
    report = validate(collapsed)
    assert report.valid
    assert [f.requirement for f in report.warnings] == ["POSE-4"]
