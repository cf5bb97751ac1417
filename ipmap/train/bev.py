"""A bird's-eye view of one depth image in the planning frame, as network input.

The depth image's points are moved into the planning (base) frame and counted per grid cell
and height band; one more channel marks the straight line from the start to the goal. In
this form an obstacle in the robot's way is a blob on that line, in the same coordinates as
the path's key points, which a small convolutional network learns from far fewer samples
than it needs to find the same geometry in the raw image. Only the depth image and the
camera's pose in the base frame are used: what the robot has when it plans.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ipmap.geometry.camera import Camera, transform_points


@dataclass(frozen=True)
class BevGrid:
    """Grid layout: rows run forward (x) from the start, columns left to right in y
    (column 0 is the rightmost, most negative y), so mirroring y flips the columns."""

    cell_m: float = 0.2
    forward_m: float = 9.6
    """Rows cover x in [0, forward_m)."""
    lateral_m: float = 9.6
    """Columns cover y in [-lateral_m / 2, lateral_m / 2)."""
    band_edges_m: tuple[float, ...] = tuple(-1.5 + 0.25 * k for k in range(15))
    """Height bands (z in the planning frame) counted as separate channels; which bands are
    ground and which are obstacles is left to the network, so the base frame's height above
    the ground need not be known."""
    goal_line_sigma_m: float = 0.4
    """Width of the goal-line channel, exp(-(distance / sigma)^2)."""

    @property
    def shape(self) -> tuple[int, int]:
        return (int(round(self.forward_m / self.cell_m)), int(round(self.lateral_m / self.cell_m)))

    @property
    def n_bands(self) -> int:
        return len(self.band_edges_m) - 1

    @property
    def channels(self) -> int:
        """The height bands and the goal line."""
        return self.n_bands + 1

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) x and y of every cell centre."""
        h, w = self.shape
        x = (np.arange(h) + 0.5) * self.cell_m
        y = (np.arange(w) + 0.5) * self.cell_m - self.lateral_m / 2
        return np.meshgrid(x, y, indexing="ij")


def bev_image(
    grid: BevGrid, depth_m: np.ndarray, camera: Camera, T_base_cam: np.ndarray, goal: np.ndarray
) -> np.ndarray:
    """(channels, H, W) float32: log(1 + points) per cell and height band, then the goal
    line. ``depth_m`` is (h, w) metres (0 = no return) for ``camera`` at that size;
    ``T_base_cam`` the camera pose in the planning frame; ``goal`` (3,) in that frame."""
    h, w = grid.shape
    n_bands = grid.n_bands
    # Depth 0 is no return: back-project the strictly positive pixels only.
    p_cam = camera.backproject(depth_m, min_depth_m=float(np.finfo(np.float32).tiny))
    p = transform_points(T_base_cam, p_cam.astype(np.float64))
    row = np.floor(p[:, 0] / grid.cell_m).astype(np.int64)
    col = np.floor((p[:, 1] + grid.lateral_m / 2) / grid.cell_m).astype(np.int64)
    band = np.searchsorted(np.asarray(grid.band_edges_m), p[:, 2], side="right") - 1
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w) & (band >= 0) & (band < n_bands)
    flat = (band[inside] * h + row[inside]) * w + col[inside]
    counts = np.bincount(flat, minlength=n_bands * h * w).reshape(n_bands, h, w)
    out = np.empty((n_bands + 1, h, w), np.float32)
    np.log1p(counts, out=out[:n_bands], casting="unsafe")
    out[n_bands] = goal_line(grid, goal)
    return out


def goal_line(grid: BevGrid, goal: np.ndarray) -> np.ndarray:
    """(H, W) closeness of each cell centre to the segment from the start to the goal."""
    x, y = grid.cell_centres()
    g = np.asarray(goal[:2], np.float64)
    length2 = float(g @ g)
    t = np.clip((x * g[0] + y * g[1]) / length2, 0.0, 1.0) if length2 > 0 else 0.0
    d2 = (x - t * g[0]) ** 2 + (y - t * g[1]) ** 2
    return np.exp(-d2 / grid.goal_line_sigma_m**2).astype(np.float32)


__all__ = ["BevGrid", "bev_image", "goal_line"]
