"""Euclidean signed distance fields (exact transforms from scipy)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def signed_distance(obstacle: np.ndarray, spacing_m: float | tuple) -> np.ndarray:
    """Signed distance (metres) to the boundary of ``obstacle`` cells, in any dimension.

    Positive in free cells (distance from the cell centre to the nearest obstacle cell centre
    minus half a cell, i.e. to the obstacle's edge), negative inside obstacles (distance to
    the nearest free cell, likewise). No obstacle at all gives +inf everywhere.
    """
    obstacle = np.asarray(obstacle, dtype=bool)
    spacing = np.broadcast_to(np.asarray(spacing_m, dtype=np.float64), (obstacle.ndim,))
    half = 0.5 * float(np.min(spacing))
    if not obstacle.any():
        return np.full(obstacle.shape, np.inf, dtype=np.float32)
    outside = ndimage.distance_transform_edt(~obstacle, sampling=spacing)
    if obstacle.all():
        return (-np.full(obstacle.shape, np.inf)).astype(np.float32)
    inside = ndimage.distance_transform_edt(obstacle, sampling=spacing)
    sdf = np.where(obstacle, -(inside - half), outside - half)
    return sdf.astype(np.float32)


def esdf_3d(voxel_coords: np.ndarray, voxel_m: float, lo_xyz: np.ndarray, hi_xyz: np.ndarray,
            max_bytes: int = 2 * 1024**3) -> tuple[np.ndarray, np.ndarray]:
    """3-D signed distance over the box [lo, hi] from occupied voxels (integer coords of
    ``floor(p / voxel_m)``). Returns (sdf (nx, ny, nz) float32, world centre of voxel 0)."""
    from ipmap.errors import ConfigError

    lo_v = np.floor(np.asarray(lo_xyz) / voxel_m).astype(np.int64)
    hi_v = np.floor(np.asarray(hi_xyz) / voxel_m).astype(np.int64)
    shape = hi_v - lo_v + 1
    n = int(np.prod(shape))
    if n * 13 > max_bytes:  # bool + float64 distance + float32 result
        raise ConfigError(f"3-D ESDF of {shape[0]}x{shape[1]}x{shape[2]} voxels needs "
                          f"{n * 13 / 1e9:.1f} GB; use a coarser resolution or a smaller volume")
    occ = np.zeros(tuple(shape), dtype=bool)
    v = voxel_coords - lo_v
    ok = np.all((v >= 0) & (v < shape), axis=1)
    occ[v[ok, 0], v[ok, 1], v[ok, 2]] = True
    sdf = signed_distance(occ, voxel_m)
    origin = (lo_v + 0.5) * voxel_m
    return sdf, origin
