"""Rigid-transform helpers on 4x4 matrices and (x, y, z, w) quaternions.

Conventions: ``T_a_b`` maps points from frame b into frame a (``p_a = T_a_b @ p_b``).
Quaternions are scalar-last (x, y, z, w), as in ROS and scipy.

The conversions are written here in numpy (a few lines each, checked against
``scipy.spatial.transform.Rotation`` in the tests) rather than imported from scipy: importing
``scipy.spatial`` takes about 0.25 s, half the time it takes to decode 300 depth images, and
every command that opens a recording would pay it.
"""

from __future__ import annotations

import numpy as np

#: A quaternion whose norm is further than this from 1 is rejected rather than normalised.
QUAT_NORM_TOLERANCE = 1e-3


def quat_is_unit(q: np.ndarray, tol: float = QUAT_NORM_TOLERANCE) -> np.ndarray:
    """True where quaternion rows are finite and of unit norm within ``tol``."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1)
    return np.all(np.isfinite(q), axis=-1) & (np.abs(norm - 1.0) <= tol)


def quat_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4), x-y-z-w, normalised first.
    A zero or non-finite quaternion is a ValueError (as in scipy)."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(norm) & (norm > 0)):
        raise ValueError("a quaternion of zero norm (or not finite) is no rotation")
    q = q / norm
    x, y, z, w = np.moveaxis(q, -1, 0)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    rows = (
        (x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)),
        (2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)),
        (2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2),
    )
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), x-y-z-w, of rotation matrices (..., 3, 3).

    A block that is not orthogonal to 1e-12 is first replaced by the nearest rotation (SVD),
    as scipy does. Each quaternion is built from the largest of its four squared components
    (trace or a diagonal entry: Shepperd's method, numerically safe at every angle), so
    the sign of w is not normalised, again as scipy's ``as_quat()``. A matrix whose
    determinant is not positive (a reflection, a degenerate or non-finite block) is a
    ValueError, as in scipy."""
    R = np.array(R, dtype=np.float64, copy=True)
    batch = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    # (non-finite first: numpy's SVD below does not return on inf)
    if len(m) and not (np.isfinite(m).all() and np.all(np.linalg.det(m) > 0)):
        raise ValueError("not a rotation matrix: not finite, or its determinant not positive")
    gram = m @ np.swapaxes(m, -1, -2)
    bad = ~np.all(np.abs(gram - np.eye(3)) <= 1e-12, axis=(-2, -1))
    if np.any(bad):
        U, _, Vt = np.linalg.svd(m[bad])
        m[bad] = U @ Vt
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    trace = diag.sum(axis=-1)
    choice = np.argmax(np.concatenate([diag, trace[:, None]], axis=-1), axis=-1)
    q = np.empty((len(m), 4))
    n = np.arange(len(m))
    for i in range(3):  # the largest component is x, y or z
        rows = n[choice == i]
        j, k = (i + 1) % 3, (i + 2) % 3
        mm = m[rows]
        q[rows, i] = 1.0 - trace[rows] + 2.0 * mm[:, i, i]
        q[rows, j] = mm[:, j, i] + mm[:, i, j]
        q[rows, k] = mm[:, k, i] + mm[:, i, k]
        q[rows, 3] = mm[:, k, j] - mm[:, j, k]
    rows = n[choice == 3]  # the largest is w
    mm = m[rows]
    q[rows, 0] = mm[:, 2, 1] - mm[:, 1, 2]
    q[rows, 1] = mm[:, 0, 2] - mm[:, 2, 0]
    q[rows, 2] = mm[:, 1, 0] - mm[:, 0, 1]
    q[rows, 3] = 1.0 + trace[rows]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q.reshape(*batch, 4)


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (N, 4) at fractions t (N,),
    along the shorter arc; t = 0 and t = 1 give q0 and (up to sign) q1."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.array(q1, dtype=np.float64, copy=True)
    t = np.asarray(t, dtype=np.float64)[:, None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.minimum(np.abs(dot), 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    small = sin < 1e-9  # nearly equal: linear interpolation is exact to rounding there
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(small, t, np.sin(t * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def euler_xyz_to_matrix(angles: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) from extrinsic x-y-z Euler angles (N, 3), in radians:
    R = Rz(angles[2]) Ry(angles[1]) Rx(angles[0])."""
    a = np.asarray(angles, dtype=np.float64)
    ca, cb, cc = np.cos(a[:, 0]), np.cos(a[:, 1]), np.cos(a[:, 2])
    sa, sb, sc = np.sin(a[:, 0]), np.sin(a[:, 1]), np.sin(a[:, 2])
    R = np.empty((len(a), 3, 3))
    R[:, 0] = np.stack([cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa], axis=-1)
    R[:, 1] = np.stack([sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa], axis=-1)
    R[:, 2] = np.stack([-sb, cb * sa, cb * ca], axis=-1)
    return R


def matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    """Extrinsic x-y-z Euler angles (N, 3) of rotation matrices (N, 3, 3), the inverse of
    :func:`euler_xyz_to_matrix` with the middle (y) angle in [-pi/2, pi/2]. At that angle's
    limits (gimbal lock) the z angle is set to 0 and x carries the rest, as scipy does."""
    R = np.asarray(R, dtype=np.float64)
    sb = np.clip(-R[:, 2, 0], -1.0, 1.0)
    b = np.arcsin(sb)
    locked = np.abs(sb) > 1.0 - 1e-12
    # locked: R = Ry(+-pi/2) Rx(a), whose second row is (0, cos a, -sin a)
    a = np.where(
        locked,
        np.arctan2(-R[:, 1, 2], R[:, 1, 1]),
        np.arctan2(R[:, 2, 1], R[:, 2, 2]),
    )
    c = np.where(locked, 0.0, np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    return np.stack([a, b, c], axis=-1)


def pose_matrix(translation: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """4x4 pose(s) from translation(s) (..., 3) and quaternion(s) (..., 4), x-y-z-w order."""
    translation = np.asarray(translation, dtype=np.float64)
    quat = np.asarray(quat_xyzw, dtype=np.float64)
    batch = translation.shape[:-1]
    rot = quat_to_matrix(quat.reshape(-1, 4)).reshape(*batch, 3, 3)
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = rot
    T[..., :3, 3] = translation
    T[..., 3, 3] = 1.0
    return T


def matrix_to_translation_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split 4x4 pose(s) into translation (..., 3) and x-y-z-w quaternion (..., 4)."""
    T = np.asarray(T, dtype=np.float64)
    batch = T.shape[:-2]
    quat = matrix_to_quat(T[..., :3, :3].reshape(-1, 3, 3)).reshape(*batch, 4)
    return T[..., :3, 3].copy(), quat


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Project the rotation block(s) onto SO(3) (nearest rotation, via SVD)."""
    T = np.array(T, dtype=np.float64, copy=True)
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    R = U @ Vt
    flip = np.linalg.det(R) < 0
    if np.any(flip):
        U[flip, :, -1] *= -1
        R = U @ Vt
    T[..., :3, :3] = R
    return T


def rotation_error(T: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    """True where the 3x3 block of T(s) is not a rotation within ``tol`` (max |R^T R - I|)."""
    R = np.asarray(T, dtype=np.float64)[..., :3, :3]
    RtR = np.swapaxes(R, -1, -2) @ R
    dev = np.abs(RtR - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(R)
    return ~np.isfinite(dev) | (dev > tol) | (det < 0)


def interpolate_poses(
    stamps: np.ndarray, poses: np.ndarray, query: np.ndarray, max_gap_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate poses at ``query`` times: linear translation, quaternion slerp.

    ``stamps`` must be strictly increasing. A query is answered only if it lies inside the
    sampled span and the nearest sample is at most ``max_gap_s`` away (no extrapolation).
    Returns ``(poses at query (M, 4, 4), valid mask (M,))``; invalid rows are NaN.
    """
    stamps = np.asarray(stamps, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64)
    if len(stamps) > 1 and not np.all(np.diff(stamps) > 0):
        raise ValueError("interpolate_poses: the stamps must be strictly increasing")
    out = np.full((len(query), 4, 4), np.nan)
    valid = np.zeros(len(query), dtype=bool)
    if len(stamps) == 0 or len(query) == 0:
        return out, valid
    hi = np.searchsorted(stamps, query, side="left")
    exact = (hi < len(stamps)) & (stamps[np.minimum(hi, len(stamps) - 1)] == query)
    inside = (hi > 0) & (hi < len(stamps))
    lo = np.clip(hi - 1, 0, len(stamps) - 1)
    hi_c = np.clip(hi, 0, len(stamps) - 1)
    nearest_gap = np.minimum(np.abs(query - stamps[lo]), np.abs(stamps[hi_c] - query))
    valid = exact | (inside & (nearest_gap <= max_gap_s))
    if not np.any(valid):
        return out, valid
    if len(stamps) == 1:
        out[valid] = poses[0]
        return out, valid
    quats = matrix_to_quat(poses[:, :3, :3])
    q = query[valid]
    i = np.clip(np.searchsorted(stamps, q, side="right") - 1, 0, len(stamps) - 2)
    frac = np.clip((q - stamps[i]) / (stamps[i + 1] - stamps[i]), 0.0, 1.0)
    out[valid, :3, :3] = quat_to_matrix(slerp(quats[i], quats[i + 1], frac))
    out[valid, :3, 3] = np.stack(
        [np.interp(q, stamps, poses[:, :3, 3][:, k]) for k in range(3)], axis=-1
    )
    out[valid, 3, :] = (0.0, 0.0, 0.0, 1.0)
    # a query at a sample's own time gets that sample's pose, bit for bit
    hit = exact[valid]
    out[np.flatnonzero(valid)[hit]] = poses[np.minimum(hi[valid][hit], len(stamps) - 1)]
    return out, valid


def rotation_angle(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Angle (rad) of the relative rotation between pose(s) a and b."""
    R = np.swapaxes(T_a[..., :3, :3], -1, -2) @ T_b[..., :3, :3]
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))
