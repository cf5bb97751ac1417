"""Rigid-transform helpers on 4x4 matrices and (x, y, z, w) quaternions.

Conventions: ``T_a_b`` maps points from frame b into frame a (``p_a = T_a_b @ p_b``).
Quaternions are scalar-last (x, y, z, w), as in ROS and scipy.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

#: A quaternion whose norm is further than this from 1 is rejected rather than normalised.
QUAT_NORM_TOLERANCE = 1e-3


def quat_is_unit(q: np.ndarray, tol: float = QUAT_NORM_TOLERANCE) -> np.ndarray:
    """True where quaternion rows are finite and of unit norm within ``tol``."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1)
    return np.all(np.isfinite(q), axis=-1) & (np.abs(norm - 1.0) <= tol)


def pose_matrix(translation: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """4x4 pose(s) from translation(s) (..., 3) and quaternion(s) (..., 4), x-y-z-w order."""
    translation = np.asarray(translation, dtype=np.float64)
    quat = np.asarray(quat_xyzw, dtype=np.float64)
    batch = translation.shape[:-1]
    rot = Rotation.from_quat(quat.reshape(-1, 4)).as_matrix().reshape(*batch, 3, 3)
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = rot
    T[..., :3, 3] = translation
    T[..., 3, 3] = 1.0
    return T


def matrix_to_translation_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split 4x4 pose(s) into translation (..., 3) and x-y-z-w quaternion (..., 4)."""
    T = np.asarray(T, dtype=np.float64)
    batch = T.shape[:-2]
    quat = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(*batch, 4)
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
    rots = Rotation.from_matrix(poses[:, :3, :3])
    slerp = Slerp(stamps, rots)
    q = query[valid]
    out[valid, :3, :3] = slerp(q).as_matrix()
    out[valid, :3, 3] = np.stack(
        [np.interp(q, stamps, poses[:, :3, 3][:, k]) for k in range(3)], axis=-1
    )
    out[valid, 3, :] = (0.0, 0.0, 0.0, 1.0)
    return out, valid


def rotation_angle(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """Angle (rad) of the relative rotation between pose(s) a and b."""
    R = np.swapaxes(T_a[..., :3, :3], -1, -2) @ T_b[..., :3, :3]
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))
