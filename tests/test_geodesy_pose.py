import numpy as np

from sfmap_format.geodesy import (
    ecef2geodetic,
    ecef_to_enu_rotation,
    enu2geodetic,
    geodetic2ecef,
    geodetic2enu,
    rebase_enu,
)
from sfmap_format.pose import (
    invert_pose,
    is_rotation_matrix,
    matrix_to_quat_wxyz,
    pose_matrix,
    quat_wxyz_to_matrix,
    quat_xyzw_to_wxyz,
)


def test_geodetic_to_ecef_reference_points():
    # WGS 84 semi-major axis on the equator and the polar radius at the pole.
    assert np.allclose(geodetic2ecef(0.0, 0.0, 0.0), [6378137.0, 0.0, 0.0], atol=1e-6)
    assert np.allclose(geodetic2ecef(90.0, 0.0, 0.0), [0.0, 0.0, 6356752.314245], atol=1e-4)
    lat, lon, h = ecef2geodetic(geodetic2ecef(48.1, 11.5, 520.0))
    assert np.allclose([lat, lon, h], [48.1, 11.5, 520.0], atol=1e-9)


def test_enu_axes_point_east_north_up():
    origin = (48.0, 11.0, 500.0)
    north = geodetic2enu(48.001, 11.0, 500.0, *origin)
    east = geodetic2enu(48.0, 11.001, 500.0, *origin)
    assert north[1] > 110 and abs(north[0]) < 1e-6
    assert east[0] > 70 and abs(east[1]) < 0.01
    rotation = ecef_to_enu_rotation(48.0, 11.0)
    assert np.allclose(rotation @ rotation.T, np.eye(3))


def test_enu_round_trip_over_20_km_is_sub_millimetre():
    rng = np.random.default_rng(0)
    origin = (37.7749, -122.4194, 10.0)
    enu = rng.uniform(-20000, 20000, (1000, 3)) * np.array([1, 1, 0.01])
    lat, lon, h = enu2geodetic(enu, *origin)
    back = geodetic2enu(lat, lon, h, *origin)
    assert np.abs(back - enu).max() < 1e-3


def test_rebase_between_origins_is_exact_and_rigid():
    rng = np.random.default_rng(1)
    a, b = (48.10, 11.50, 500.0), (48.25, 11.70, 620.0)  # about 20 km apart
    t = rng.uniform(-500, 500, (50, 3))
    rotations = quat_wxyz_to_matrix(_random_quats(rng, 50))
    t_b, r_b = rebase_enu(t, rotations, a, b)
    # Same geodetic positions either way.
    direct = geodetic2enu(*enu2geodetic(t, *a), *b)
    assert np.abs(t_b - direct).max() < 1e-3
    assert is_rotation_matrix(r_b).all()
    t_back, r_back = rebase_enu(t_b, r_b, b, a)
    assert np.abs(t_back - t).max() < 1e-6 and np.abs(r_back - rotations).max() < 1e-9


def _random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quaternion_conventions_round_trip():
    rng = np.random.default_rng(2)
    q = _random_quats(rng, 20)
    q[q[:, 0] < 0] *= -1
    assert np.allclose(matrix_to_quat_wxyz(quat_wxyz_to_matrix(q)), q)
    # 90 degrees about z: x axis goes to y.
    rz = quat_wxyz_to_matrix([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(rz @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(quat_xyzw_to_wxyz([0.1, 0.2, 0.3, 0.9]), [0.9, 0.1, 0.2, 0.3])
    T = pose_matrix([1, 2, 3], q[0])
    assert np.allclose(invert_pose(T) @ T, np.eye(4))
