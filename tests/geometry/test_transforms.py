from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ipmap.geometry.transforms import interpolate_poses, invert, pose_matrix, quat_is_unit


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
