"""iPlanner's recipe against a straightforward, loop-based re-implementation."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d
from scipy import ndimage

from ipmap.maps.cost_models import CostConfig, iplanner_recipe_cost


def straightforward_recipe(obstacle_pts, free_pts, voxel=0.05, radius=0.3, clear=1.0, sigma=2.5):
    """iPlanner's data-generation recipe, written out step by step with plain loops."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(obstacle_pts))
    pcd = pcd.voxel_down_sample(voxel)
    pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=50, std_ratio=2.0)
    obs = np.asarray(pcd.points)
    min_x, max_x = min(p[0] for p in obs), max(p[0] for p in obs)
    min_y, max_y = min(p[1] for p in obs), max(p[1] for p in obs)
    num_x = math.ceil(((max_x - min_x) + 2 * clear) / voxel / 10) * 10
    num_y = math.ceil(((max_y - min_y) + 2 * clear) / voxel / 10) * 10
    start_x = (min_x + max_x) / 2 - num_x / 2 * voxel
    start_y = (min_y + max_y) / 2 - num_y / 2 * voxel
    grid = np.zeros((num_x, num_y))
    for p in obs:
        ix, iy = round((p[0] - start_x) / voxel), round((p[1] - start_y) / voxel)
        if 0 <= ix < num_x and 0 <= iy < num_y:
            grid[ix, iy] = 1
    grid = ndimage.gaussian_filter(grid, sigma=radius / voxel)
    grid = grid / (grid.max() + 1e-5)
    inflated = grid > 0.3
    free = np.ones((num_x, num_y))
    for p in free_pts:
        ix, iy = round((p[0] - start_x) / voxel), round((p[1] - start_y) / voxel)
        if 0 <= ix < num_x and 0 <= iy < num_y:
            free[ix, iy] = 0
    free = ndimage.gaussian_filter(free, sigma=sigma)
    free = free / free.max()
    free[free < 0.7] = 0
    free[inflated] = 1
    dist = ndimage.distance_transform_edt(free)
    cost = np.log(ndimage.gaussian_filter(dist, sigma=sigma) + 1.00001)
    return cost, (start_x, start_y)


def test_iplanner_recipe_matches_straightforward_version():
    rng = np.random.default_rng(1)
    # two boxes' walls and a floor patch with a hole (unobserved area)
    walls = []
    for cx, cy in ((1.0, 1.0), (3.0, 2.2)):
        t = rng.uniform(0, 1, (600, 1))
        z = rng.uniform(0.3, 0.7, (600, 1))
        walls.append(
            np.hstack([cx + 0.5 * np.cos(2 * np.pi * t), cy + 0.5 * np.sin(2 * np.pi * t), z])
        )
    obstacles = np.vstack(walls + [[[9.0, 9.0, 0.5]]])  # plus an isolated outlier
    floor = np.c_[rng.uniform(-0.5, 4.5, (8000, 2)), np.zeros(8000)]
    floor = floor[np.hypot(floor[:, 0] - 2.0, floor[:, 1] - 3.5) > 0.6]
    ours = iplanner_recipe_cost(obstacles, floor, CostConfig(model="iplanner"))
    ref, start = straightforward_recipe(obstacles, floor)
    assert ours.cost.shape == ref.shape
    assert ours.cost.shape[0] % 10 == 0 and ours.cost.shape[1] % 10 == 0
    np.testing.assert_allclose(ours.grid.origin_xy, start, atol=1e-9)
    np.testing.assert_allclose(ours.cost, ref, atol=1e-5)
    # the outlier was removed: the grid does not stretch to (9, 9)
    assert ours.grid.origin_xy[0] + ours.grid.shape[0] * 0.05 < 8.0
    # cost is ~0 in open observed floor, higher in the unobserved hole and in obstacles
    c = ours.grid.cell_of(np.array([[2.0, 3.5], [1.0, 1.0], [0.0, 3.0]]))
    v = ours.cost[c[:, 0], c[:, 1]]
    assert v[2] < 0.05 and v[0] > 0.5 and v[1] > 0.5
