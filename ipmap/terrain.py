"""Terrain analysis: which points are obstacles, which are ground, and how high the ground is.

Two modes:

* ``absolute`` is iPlanner's rule: obstacle if ``ground_band < z < 1.5 h``, ground if
  ``|z| < ground_band``, with ``h`` the mean height of the robot base (FORMATS.md section 2).
  It assumes the world z = 0 plane is the floor.
* ``relative`` estimates a ground elevation per cell, then classifies each point by its
  height above local ground, so slopes, ramps and odometry frames whose z = 0 is not the
  floor work. Ground estimation follows the idea of the CMU exploration stack's terrain
  analysis (a low quantile of z per planar cell), made robust to object tops by accepting
  a cell as ground only when it is not higher than the lowest cell around it by more than
  a slope allowance; other cells take the elevation of the nearest ground cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ipmap.costmap import Grid2D
from ipmap.errors import DataError


@dataclass
class TerrainConfig:
    """Obstacle / ground classification."""

    mode: str = "relative"
    """``relative`` (ground-relative, default) or ``absolute`` (iPlanner's rule)."""
    obstacle_height_m: float = 0.2
    """relative: points higher than this above local ground are obstacles ..."""
    robot_height_m: float = 0.7
    """... up to this height; higher points (ceilings, overhangs) are not obstacles."""
    ground_quantile: float = 0.1
    """relative: the low quantile of z in a cell taken as its ground candidate."""
    ground_window_m: float = 4.0
    """relative: neighbourhood over which a ground cell must be among the lowest."""
    max_slope: float = 0.15
    """relative: steepest ground accepted (rise over run) inside that neighbourhood."""
    ground_tolerance_m: float = 0.1
    """relative: extra height allowance for ground candidates (sensor noise)."""
    ground_band_m: float = 0.25
    """absolute: |z| below this is ground, obstacles start above it."""
    base_height_m: float | None = None
    """absolute: mean base height h (from odometry when None and known, else robot height)."""


@dataclass
class TerrainResult:
    obstacle: np.ndarray
    """(N,) bool per point."""
    ground: np.ndarray
    """(N,) bool per point (traversable surface)."""
    ground_height: np.ndarray
    """Grid-shaped ground elevation, metres (zeros in absolute mode)."""
    height_above_ground: np.ndarray
    """(N,) per point."""
    cells: np.ndarray | None = None
    """(N, 2) each point's cell in the grid (may lie outside it)."""


def _cell_low_quantile(ij: np.ndarray, z: np.ndarray, shape: tuple[int, int],
                       q: float) -> np.ndarray:
    """Per-cell q-quantile of z (NaN for empty cells), vectorised with one integer sort.

    z is quantised to 1 mm and packed below the cell index, so a single ``np.sort`` of int64
    keys orders points by (cell, z); a lexsort of two arrays is several times slower.
    """
    lin = ij[:, 0] * shape[1] + ij[:, 1]
    z0 = float(z.min())
    zq = np.round((z - z0) * 1000.0).astype(np.int64)
    bits = max(1, int(zq.max()).bit_length())
    keys = (lin << bits) | zq
    # A fused cloud comes out in voxel order, so its keys are nearly sorted already: then
    # numpy's stable sort (timsort, which merges existing runs) is ~15x faster than quicksort;
    # on an unordered cloud quicksort is the faster one.
    nearly_sorted = len(keys) > 1 and np.count_nonzero(keys[1:] >= keys[:-1]) > 0.9 * len(keys)
    keys = np.sort(keys, kind="stable" if nearly_sorted else "quicksort")
    cell = keys >> bits
    starts = np.flatnonzero(np.concatenate(([True], cell[1:] != cell[:-1])))
    counts = np.diff(np.append(starts, len(cell)))
    pick = starts + np.floor(q * (counts - 1)).astype(np.int64)
    out = np.full(shape[0] * shape[1], np.nan)
    out[cell[starts]] = (keys[pick] & ((1 << bits) - 1)) / 1000.0 + z0
    return out.reshape(shape)


def _window_min(a: np.ndarray, window_cells: float, block: int = 4) -> np.ndarray:
    """Minimum over a square window of ~window_cells, computed on ``block``-times coarser
    cells (min-pooled) so that large windows stay cheap; the window is rounded up to whole
    blocks, which only makes the neighbourhood slightly larger."""
    if window_cells < 4 * block:
        return ndimage.minimum_filter(a, size=max(3, int(round(window_cells)) | 1), mode="nearest")
    nx, ny = a.shape
    px, py = (-nx) % block, (-ny) % block
    padded = np.pad(a, ((0, px), (0, py)), mode="edge")
    coarse = padded.reshape(padded.shape[0] // block, block, -1, block).min(axis=(1, 3))
    w = int(np.ceil(window_cells / block)) | 1
    coarse = ndimage.minimum_filter(coarse, size=w, mode="nearest")
    return np.repeat(np.repeat(coarse, block, axis=0), block, axis=1)[:nx, :ny]


def estimate_ground(points: np.ndarray, grid: Grid2D, cfg: TerrainConfig,
                    cells: np.ndarray | None = None) -> np.ndarray:
    """Ground elevation per cell (metres), from all points of a cloud (``cells``: their
    cells, when already known)."""
    ij = grid.cell_of(points[:, :2]) if cells is None else cells
    ok = grid.inside(ij)
    low = _cell_low_quantile(ij[ok], points[ok, 2], grid.shape, cfg.ground_quantile)
    seen = np.isfinite(low)
    if not seen.any():
        raise DataError("no points inside the map grid: cannot estimate the ground")
    filled = np.where(seen, low, np.inf)
    local_min = _window_min(filled, cfg.ground_window_m / grid.resolution_m)
    allowance = cfg.ground_tolerance_m + cfg.max_slope * cfg.ground_window_m / 2
    is_ground = seen & (low - local_min <= allowance)
    if not is_ground.any():
        raise DataError("no ground found: every cell is far above its neighbourhood minimum")
    _, idx = ndimage.distance_transform_edt(~is_ground, return_indices=True)
    ground = low[idx[0], idx[1]]
    # Light smoothing keeps ramps linear and removes per-cell quantile noise.
    return ndimage.gaussian_filter(ground, sigma=1.0, mode="nearest")


def classify(points: np.ndarray, grid: Grid2D, cfg: TerrainConfig,
             base_heights: np.ndarray | None = None) -> TerrainResult:
    """Classify points into obstacle / ground (and neither: overhangs, noise below ground)."""
    if len(points) == 0:
        raise DataError("the point cloud is empty: nothing to classify")
    z = points[:, 2]
    cells = grid.cell_of(points)
    if cfg.mode == "absolute":
        h = cfg.base_height_m
        if h is None:
            h = float(np.mean(base_heights)) if base_heights is not None and len(base_heights) \
                else cfg.robot_height_m / 1.5
        band = cfg.ground_band_m
        obstacle = (z > band) & (z < 1.5 * h)
        ground = (z > -band) & (z < band)
        ground_height = np.zeros(grid.shape)
        hag = z.copy()
    elif cfg.mode == "relative":
        ground_height = estimate_ground(points, grid, cfg, cells)
        ix = np.clip(cells[:, 0], 0, grid.shape[0] - 1)
        iy = np.clip(cells[:, 1], 0, grid.shape[1] - 1)
        hag = z - ground_height[ix, iy]
        obstacle = (hag > cfg.obstacle_height_m) & (hag < cfg.robot_height_m)
        ground = np.abs(hag) <= cfg.obstacle_height_m
    else:
        raise DataError(f"unknown terrain mode {cfg.mode!r} (absolute or relative)")
    return TerrainResult(obstacle, ground, ground_height.astype(np.float32), hag, cells)
