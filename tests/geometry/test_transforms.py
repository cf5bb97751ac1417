from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from ipmap.geometry.transforms import (
    euler_xyz_to_matrix,
    interpolate_poses,
    invert,
    matrix_to_euler_xyz,
    matrix_to_quat,
    pose_matrix,
    quat_is_unit,
    quat_to_matrix,
    slerp,
)


def _pose(yaw_deg, t):
    q = Rotation.from_euler("z", yaw_deg, degrees=True).as_quat()
    return pose_matrix(np.asarray(t, float), q)


def test_invert_is_inverse():
    T = _pose(33.0, [1.0, -2.0, 0.5])
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)


def test_interpolation_slerp_and_linear_translation():
    stamps = np.array([0.0, 1.0])
    poses = np.stack([_pose(0.0, [0, 0, 0]), _pose(90.0, [2, 0, 0])])
    out, ok = interpolate_poses(stamps, poses, np.array([0.5, 0.25]), max_gap_s=1.0)
    assert ok.all()
    np.testing.assert_allclose(out[0], _pose(45.0, [1, 0, 0]), atol=1e-12)
    np.testing.assert_allclose(out[1], _pose(22.5, [0.5, 0, 0]), atol=1e-12)


def test_interpolation_never_extrapolates_or_bridges_gaps():
    stamps = np.array([0.0, 0.01, 1.0, 1.01])
    poses = np.stack([_pose(0, [0, 0, 0])] * 4)
    q = np.array([-0.001, 0.005, 0.5, 1.005, 1.02, 0.995])
    _, ok = interpolate_poses(stamps, poses, q, max_gap_s=0.02)
    assert ok.tolist() == [False, True, False, True, False, True]


def test_quaternion_unit_check():
    assert quat_is_unit(
        np.array([[0, 0, 0, 1.0], [0, 0, 0, 1.0005], [0, 0, 0, 2.0], [np.nan, 0, 0, 1]])
    ).tolist() == [True, True, False, False]


# The numpy conversions against scipy's Rotation, which they replace (for start-up time).


def _random_quats(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    # rotations near 180 degrees about each axis and near identity exercise every branch
    q[:4] = [[1, 1e-9, 0, 1e-8], [0, 1, 1e-9, 0], [1e-9, 0, 1, 0], [1e-9, 0, 0, 1]]
    return q * rng.uniform(0.5, 2.0, size=(n, 1))  # not normalised


def test_quat_to_matrix_matches_scipy():
    q = _random_quats(500)
    np.testing.assert_allclose(
        quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), rtol=0, atol=1e-15
    )


def test_matrix_to_quat_matches_scipy_sign_included():
    R = Rotation.from_quat(_random_quats(500, seed=1)).as_matrix()
    np.testing.assert_allclose(
        matrix_to_quat(R), Rotation.from_matrix(R).as_quat(), rtol=0, atol=1e-15
    )
    # a block rounded to a few digits is projected onto SO(3) first, as scipy does
    rough = np.round(R[:50], 4)
    np.testing.assert_allclose(
        matrix_to_quat(rough), Rotation.from_matrix(rough).as_quat(), rtol=0, atol=1e-12
    )


def test_matrix_to_quat_round_trip():
    q = _random_quats(200, seed=2)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    back = matrix_to_quat(quat_to_matrix(q))
    # q and -q are one rotation
    assert np.allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-14)


def test_interpolation_matches_scipy_slerp():
    rng = np.random.default_rng(3)
    stamps = np.cumsum(rng.uniform(0.05, 0.2, size=40))
    R = Rotation.from_quat(_random_quats(40, seed=4))
    poses = pose_matrix(rng.normal(size=(40, 3)), R.as_quat())
    query = rng.uniform(stamps[0], stamps[-1], size=300)
    query[:3] = stamps[[0, 7, -1]]  # sample times themselves
    out, ok = interpolate_poses(stamps, poses, query, max_gap_s=1.0)
    assert ok.all()
    want = Slerp(stamps, R)(query).as_matrix()
    np.testing.assert_allclose(out[:, :3, :3], want, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out[:3], poses[[0, 7, -1]])  # bit for bit at samples


def test_slerp_takes_the_short_arc_and_hits_its_ends():
    q0 = np.array([[0.0, 0.0, 0.0, 1.0]])
    q1 = -Rotation.from_euler("z", 90, degrees=True).as_quat()[None]  # the long way round
    mid = slerp(q0, q1, np.array([0.5]))
    np.testing.assert_allclose(
        quat_to_matrix(mid),
        Rotation.from_euler("z", 45, degrees=True).as_matrix()[None],
        atol=1e-15,
    )
    np.testing.assert_array_equal(slerp(q0, q1, np.array([0.0])), q0)
    np.testing.assert_allclose(np.abs(slerp(q0, q1, np.array([1.0]))), np.abs(q1), atol=1e-16)
    same = slerp(q0, q0, np.array([0.3]))  # identical ends: no division by sin(0)
    np.testing.assert_array_equal(same, q0)


def test_euler_xyz_matches_scipy():
    angles = np.random.default_rng(5).uniform(-3, 3, size=(300, 3))
    angles[:, 1] /= 2.2  # the middle angle within (-pi/2, pi/2)
    R = euler_xyz_to_matrix(angles)
    np.testing.assert_allclose(R, Rotation.from_euler("xyz", angles).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(matrix_to_euler_xyz(R), angles, atol=1e-12)
    np.testing.assert_allclose(
        matrix_to_euler_xyz(R), Rotation.from_matrix(R).as_euler("xyz"), atol=1e-12
    )
    locked = euler_xyz_to_matrix(np.array([[0.3, np.pi / 2, 0.2]]))
    np.testing.assert_allclose(euler_xyz_to_matrix(matrix_to_euler_xyz(locked)), locked, atol=1e-12)


def test_source_path_does_not_import_scipy_spatial():
    import subprocess
    import sys

    code = (
        "import sys, ipmap.sources, ipmap.frames, ipmap.formats.iplanner_text;"
        "print('scipy.spatial' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_invalid_rotations_are_refused_as_scipy_refuses_them():
    with pytest.raises(ValueError, match="zero norm"):
        pose_matrix(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="zero norm"):
        quat_to_matrix(np.array([[np.nan, 0, 0, 1.0]]))
    inf = np.diag([np.inf, 1.0, 1.0])  # numpy's SVD never returns on it
    for bad in (np.diag([1.0, 1.0, -1.0]), np.zeros((3, 3)), np.ones((3, 3)), inf):
        with pytest.raises(ValueError, match="determinant"):
            matrix_to_quat(bad[None])
    poses = np.stack([np.eye(4)] * 3)
    with pytest.raises(ValueError, match="strictly increasing"):
        interpolate_poses(np.array([0.0, 2.0, 1.0]), poses, np.array([0.5]), 1.0)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_euler_at_gimbal_lock_follows_scipy(pitch):
    import warnings

    R = euler_xyz_to_matrix(np.array([[0.3, pitch, 0.2]]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy warns about the lock
        want = Rotation.from_matrix(R).as_euler("xyz")
    np.testing.assert_allclose(matrix_to_euler_xyz(R), want, atol=1e-12)
