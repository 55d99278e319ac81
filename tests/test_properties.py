"""Property-based tests (hypothesis) of the conventions that silent wrong results hide in:
pose inversion and composition, quaternion order, every camera model's projection, ENU /
geodetic / ECEF, depth counts and metres, nanoseconds and seconds, HDF5 and zip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sfmap_format import Camera, open_map
from sfmap_format.codecs import MAX_DEPTH_COUNT, counts_to_depth, depth_to_counts
from sfmap_format.convert import convert
from sfmap_format.geodesy import (
    ecef2enu,
    ecef2geodetic,
    enu2ecef,
    enu2geodetic,
    geodetic2ecef,
    geodetic2enu,
    rebase_enu,
)
from sfmap_format.pose import (
    invert_pose,
    matrix_to_quat_wxyz,
    pose_matrix,
    pose_parts,
    quat_wxyz_to_matrix,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
)
from sfmap_tools.common.timeconv import parse_time_ns
from sfmap_tools.importers.kapture import units_to_ns

from .conftest import write_test_map
from .test_camera_models import CASES

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
vectors = st.tuples(finite, finite, finite).map(np.array)
quaternions = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).map(np.array).filter(
    lambda q: np.linalg.norm(q) > 0.1).map(lambda q: q / np.linalg.norm(q))
poses = st.tuples(vectors, quaternions).map(lambda tq: pose_matrix(tq[0], tq[1]))
latitudes = st.floats(-89.0, 89.0)
longitudes = st.floats(-180.0, 180.0)
heights = st.floats(-500.0, 9000.0)


@given(poses)
def test_pose_inverse_composes_to_identity(T):
    np.testing.assert_allclose(T @ invert_pose(T), np.eye(4), atol=1e-8)
    np.testing.assert_allclose(invert_pose(invert_pose(T)), T, atol=1e-8)


@given(poses, poses, vectors)
def test_composition_acts_as_applying_in_turn(A, B, point):
    lhs = (A @ B) @ np.append(point, 1.0)
    rhs = A @ (B @ np.append(point, 1.0))
    np.testing.assert_allclose(lhs, rhs, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(invert_pose(A @ B), invert_pose(B) @ invert_pose(A), atol=1e-6)


@given(poses)
def test_pose_parts_round_trip_with_w_first_and_w_non_negative(T):
    t, q = pose_parts(T)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(pose_matrix(t, q), T, atol=1e-9)


@given(quaternions)
def test_quaternion_order_is_hamilton_w_first(q):
    # scipy is x, y, z, w (scalar last): the converters are inverse and agree with it.
    np.testing.assert_allclose(quat_xyzw_to_wxyz(quat_wxyz_to_xyzw(q)), q)
    expected = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    np.testing.assert_allclose(quat_wxyz_to_matrix(q), expected, atol=1e-12)
    back = matrix_to_quat_wxyz(quat_wxyz_to_matrix(q))
    assert np.allclose(back, q, atol=1e-9) or np.allclose(back, -q, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(sorted(CASES)), st.floats(0.0, 1.0), st.floats(0, 2 * np.pi),
       st.floats(0.1, 100.0))
def test_every_camera_model_projects_and_unprojects_consistently(model, fraction, phi, depth):
    params, max_angle = CASES[model]
    camera = Camera(camera_id="c", model=model, width=848, height=800, params=params)
    theta = np.radians(fraction * max_angle)
    ray = np.array([[np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)]])
    pixel, valid = camera.project(ray * depth)
    assert valid.all()
    back, ok = camera.unproject(pixel)
    assert ok.all()
    np.testing.assert_allclose(back, ray, atol=1e-7)


@settings(max_examples=60, deadline=None)
@given(latitudes, longitudes, heights)
def test_geodetic_ecef_round_trip(lat, lon, h):
    ecef = geodetic2ecef(lat, lon, h)
    lat2, lon2, h2 = ecef2geodetic(ecef)
    assert float(lat2) == pytest.approx(lat, abs=1e-9)
    assert abs(((float(lon2) - lon + 180) % 360) - 180) < 1e-9
    assert float(h2) == pytest.approx(h, abs=1e-4)


@settings(max_examples=60, deadline=None)
@given(latitudes, longitudes, heights, st.tuples(*[st.floats(-5e3, 5e3)] * 3).map(np.array))
def test_enu_geodetic_ecef_agree(lat0, lon0, h0, enu):
    lat, lon, h = enu2geodetic(enu, lat0, lon0, h0)
    np.testing.assert_allclose(geodetic2enu(lat, lon, h, lat0, lon0, h0), enu, atol=1e-4)
    ecef = enu2ecef(enu, lat0, lon0, h0)
    np.testing.assert_allclose(ecef2enu(ecef, lat0, lon0, h0), enu, atol=1e-6)
    # ENU is a rigid frame: distances are kept, and up at the origin is the ellipsoid normal.
    origin = geodetic2ecef(lat0, lon0, h0)
    assert np.linalg.norm(ecef - origin) == pytest.approx(np.linalg.norm(enu), abs=1e-6)
    above = enu2ecef(np.array([0.0, 0.0, 10.0]), lat0, lon0, h0)
    assert float(ecef2geodetic(above)[2]) == pytest.approx(h0 + 10.0, abs=1e-4)


@settings(max_examples=40, deadline=None)
@given(latitudes, longitudes, st.floats(-0.01, 0.01), st.floats(-0.01, 0.01), poses)
def test_rebase_keeps_every_pose_in_ecef(lat0, lon0, dlat, dlon, T):
    T[:3, 3] /= 10.0
    a, b = (lat0, lon0, 100.0), (lat0 + dlat, np.clip(lon0 + dlon, -180, 180), 50.0)
    t, R = rebase_enu(T[None, :3, 3], T[None, :3, :3], a, b)
    np.testing.assert_allclose(enu2ecef(t[0], *b), enu2ecef(T[:3, 3], *a), atol=1e-5)
    back_t, back_R = rebase_enu(t, R, b, a)
    np.testing.assert_allclose(back_t[0], T[:3, 3], atol=1e-5)
    np.testing.assert_allclose(back_R[0], T[:3, :3], atol=1e-9)


@given(st.lists(st.floats(0.0, 700.0), min_size=1, max_size=50), st.sampled_from(
    [0.001, 0.005, 0.01, 0.02]))
def test_depth_counts_round_trip_within_half_a_unit_and_never_wrap(metres, unit):
    depth = np.array(metres)
    counts = depth_to_counts(depth, unit)
    back = counts_to_depth(counts, unit)
    fits = (np.rint(depth / unit) >= 1) & (np.rint(depth / unit) <= MAX_DEPTH_COUNT)
    assert np.all(counts[~fits] == 0) and np.all(np.isnan(back[~fits]))
    np.testing.assert_allclose(back[fits], depth[fits], atol=unit / 2 + 1e-3 * unit + 1e-5)


@given(st.integers(0, 2 ** 62))
def test_nanoseconds_survive_text_and_unit_conversions(ns):
    assert parse_time_ns(str(ns)) == ns
    assert units_to_ns(ns, 1e-9) == ns
    assert units_to_ns(ns // 1000, 1e-6) == (ns // 1000) * 1000
    assert units_to_ns(ns // 10**9, 1.0) == (ns // 10**9) * 10**9


@settings(max_examples=8, deadline=None, suppress_health_check=[
    HealthCheck.function_scoped_fixture])
@given(st.integers(2, 12), st.integers(0, 10**6), st.booleans())
def test_hdf5_and_zip_hold_the_same_map(tmp_path: Path, frames, seed, with_depth):
    folder = tmp_path / f"m{frames}-{seed}-{with_depth}"
    folder.mkdir(exist_ok=True)
    h5 = write_test_map(folder / "m.sfmap.h5", frames=frames, seed=seed, with_depth=with_depth,
                        overwrite=True)
    zipped = folder / "m.sfmap.zip"
    convert(h5, zipped, overwrite=True)
    again = folder / "again.sfmap.h5"
    convert(zipped, again, overwrite=True)
    with open_map(h5) as a, open_map(zipped) as b, open_map(again) as c:
        assert a.map_id == b.map_id == c.map_id
        for m in (b, c):
            np.testing.assert_array_equal(m.frames.t_world_cam, a.frames.t_world_cam)
            np.testing.assert_array_equal(m.frames.q_world_cam, a.frames.q_world_cam)
            np.testing.assert_array_equal(m.frames.timestamp_ns, a.frames.timestamp_ns)
            np.testing.assert_array_equal(m.descriptors("test"), a.descriptors("test"))
            for i in range(frames):
                assert m.image_bytes(i) == a.image_bytes(i)
                assert m.depth_bytes(i) == a.depth_bytes(i)
