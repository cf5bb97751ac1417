"""Cost models: iPlanner's exact recipe, and a smooth ESDF-based cost.

The ``iplanner`` cost model reproduces the map iPlanner's data generation builds (see
:func:`iplanner_recipe_cost`). ``esdf`` is a documented function of the signed distance d to
the nearest obstacle edge and the robot radius r (see :func:`esdf_cost`). Both are entries of
:data:`ipmap.registry.COST_MODELS` (see :class:`ipmap.registry.CostModel`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ipmap._native import in_background
from ipmap.config import CostConfig, MapConfig
from ipmap.errors import DataError
from ipmap.fusion.voxels import remove_outliers, voxel_down_sample
from ipmap.geometry.bounds import column_bounds
from ipmap.maps.costmap import OBSTACLE, UNKNOWN, Grid2D, grid_around
from ipmap.registry import COST_MODELS


def esdf_cost(sdf_m: np.ndarray, unknown: np.ndarray, cfg: CostConfig) -> np.ndarray:
    """Smooth cost of a signed distance field.

    With r = robot radius, m = inflation, c0 = obstacle cost and d the signed distance:

    * d >= r + m: 0 (open space costs nothing);
    * r <= d < r + m: ((r + m - d) / m)^2, from 1 at the robot radius down to 0 (C1 at both ends);
    * d < r: 1 + (2/m)(r - d) + k (r - d)^2 with k chosen so that the cost is c0 at d = 0;
      continuous with matching slope at d = r, rising quadratically inside the radius and
      further inside obstacles (so gradients push paths out).

    Unobserved cells cost at least ``unknown_cost`` (the mask blurred by ``unknown_blur_m``).
    """
    r, m, c0 = cfg.robot_radius_m, cfg.inflation_m, cfg.obstacle_cost
    d = np.asarray(sdf_m, dtype=np.float64)
    k = max(0.0, (c0 - 1.0 - 2.0 * r / m) / (r * r)) if r > 0 else 0.0
    cost = np.zeros_like(d)
    band = (d >= r) & (d < r + m)
    cost[band] = ((r + m - d[band]) / m) ** 2
    inner = d < r
    e = r - d[inner]
    cost[inner] = 1.0 + (2.0 / m) * e + k * e * e
    if unknown is not None and unknown.any():
        sigma = cfg.unknown_blur_m / cfg.resolution_m
        soft = (
            ndimage.gaussian_filter(unknown.astype(np.float64), sigma)
            if sigma > 0
            else unknown.astype(np.float64)
        )
        cost = np.maximum(cost, cfg.unknown_cost * soft)
    return cost.astype(np.float32)


@dataclass
class IPlannerRecipeMap:
    grid: Grid2D
    cost: np.ndarray
    obstacle_points: np.ndarray
    free_points: np.ndarray
    inflated_obstacle: np.ndarray


def iplanner_recipe_grid(obstacle_xy: np.ndarray, cfg: CostConfig) -> Grid2D:
    """iPlanner's grid: obstacle bounds grown by the clear distance, cell counts rounded up to
    multiples of 10, centred on the obstacles."""
    return grid_around(
        *column_bounds(obstacle_xy, 2), cfg.resolution_m, cfg.clear_distance_m, multiple=10
    )


def iplanner_recipe_obstacles(obstacle_pts: np.ndarray, cfg: CostConfig) -> np.ndarray:
    """Step 1's obstacle filtering: Open3D's voxel downsampling, then its statistical
    outlier removal (re-implemented in ipmap.fusion.voxels: importing Open3D costs more
    than both)."""

    pts = voxel_down_sample(obstacle_pts, cfg.resolution_m)
    if len(pts) > cfg.iplanner_outlier_neighbors:
        pts = pts[remove_outliers(pts, cfg.iplanner_outlier_neighbors, cfg.iplanner_outlier_std)]
    return pts


def iplanner_recipe_cost(
    obstacle_pts: np.ndarray, free_pts: np.ndarray, cfg: CostConfig, prepared: bool = False
) -> IPlannerRecipeMap:
    """iPlanner's cost recipe: obstacle voxel downsampling and statistical outlier removal, a
    grid from the obstacle bounds, Gaussian inflation by the robot radius, the blurred
    free-space grid, the EDT, a final blur and ln(x + 1.00001)."""
    if len(obstacle_pts) == 0:
        raise DataError("no obstacle points: iPlanner's map is defined by the obstacles' bounds")
    obs = obstacle_pts if prepared else iplanner_recipe_obstacles(obstacle_pts, cfg)
    if len(obs) == 0:
        raise DataError("no obstacle points left after outlier removal")
    grid = iplanner_recipe_grid(obs[:, :2], cfg)
    sigma = cfg.iplanner_sigma_cells
    # 3. inflated obstacles
    obs_grid = np.zeros(grid.shape)
    ij = grid.cell_of(obs[:, :2])
    ij = ij[grid.inside(ij)]
    obs_grid[ij[:, 0], ij[:, 1]] = 1.0
    obs_grid = ndimage.gaussian_filter(obs_grid, sigma=cfg.robot_radius_m / cfg.resolution_m)
    obs_grid /= obs_grid.max() + 1e-5
    inflated = obs_grid > 0.3
    # 4. free space
    free_grid = np.ones(grid.shape)
    if len(free_pts):
        fij = grid.cell_of(free_pts[:, :2])
        fij = fij[grid.inside(fij)]
        free_grid[fij[:, 0], fij[:, 1]] = 0.0
    free_grid = ndimage.gaussian_filter(free_grid, sigma=sigma)
    mx = free_grid.max()
    if mx > 0:
        free_grid /= mx
    free_grid[free_grid < 0.7] = 0.0
    free_grid[inflated] = 1.0
    # 5. distance (cells) of every non-free cell to the nearest free cell
    dist = (
        ndimage.distance_transform_edt(free_grid)
        if (free_grid == 0).any()
        else np.full(grid.shape, float(max(grid.shape)))
    )
    # 6. smooth and compress
    cost = np.log(ndimage.gaussian_filter(dist, sigma=sigma) + 1.00001)
    return IPlannerRecipeMap(grid, cost.astype(np.float32), obs, free_pts, inflated)


# -- the registry entries -------------------------------------------------------------------
@dataclass
class CostInputs:
    """What a cost model's :meth:`~ipmap.registry.CostModel.build` sees: the classified points
    and the grid terrain analysis ran on."""

    obstacle_pts: np.ndarray
    """(N, 3) obstacle points."""
    ground_pts: np.ndarray
    """(M, 3) ground points."""
    data_grid: Grid2D
    """The terrain's grid: the data bounds grown by ``clear_distance_m``."""
    cfg: MapConfig
    lap: Callable[[str], None] = field(default=lambda name: None)
    """Ends a timed stage called ``name`` (shown in the build summary's ``stage_seconds``)."""


@dataclass
class CostLayers:
    """What a cost function sees: the map's other layers, on the plan's grid."""

    grid: Grid2D
    occupancy: np.ndarray
    """(nx, ny) int8: FREE, OBSTACLE or UNKNOWN."""
    esdf: np.ndarray
    """(nx, ny) signed distance to the nearest obstacle edge, m."""
    terrain: dict[str, np.ndarray]
    """ground_height, slope, step, traversable, support, edge, edge_offset."""
    cfg: MapConfig


@dataclass
class CostPlan:
    """A cost model's answer to :class:`CostInputs`: the grid the map is built on, and the
    function that makes the (nx, ny) float32 cost once the other layers exist on it."""

    grid: Grid2D
    cost: Callable[[CostLayers], np.ndarray]


class GridCostModel(ABC):
    """The usual shape of a cost model: the terrain's grid, the fusion voxel equal to the cell
    size, collisions above 1, and a cost made from the other layers. Subclasses set ``name``
    and ``description`` and write :meth:`cost`."""

    name: str
    description: str
    collision_cost = 1.0

    def fusion_voxel_m(self, resolution_m: float) -> float:
        return resolution_m

    def build(self, inputs: CostInputs) -> CostPlan:
        return CostPlan(inputs.data_grid, self.cost)

    @abstractmethod
    def cost(self, layers: CostLayers) -> np.ndarray:
        """The (nx, ny) float32 cost."""


class ESDFCostModel(GridCostModel):
    """Cost model ``esdf``: :func:`esdf_cost` of the 2-D signed distance, and on relative
    terrain at least ``untraversable_cost`` on support too steep or stepped to drive."""

    name = "esdf"
    description = "smooth in the signed distance to the nearest obstacle edge"
    collision_cost = 1.0  # the cost at the robot radius

    def cost(self, layers: CostLayers) -> np.ndarray:
        cc, tl = layers.cfg.cost, layers.terrain
        cost = esdf_cost(layers.esdf, layers.occupancy == UNKNOWN, cc)
        if layers.cfg.terrain.mode == "relative":
            # support the robot cannot stand on (slope or step over its limits)
            obstacle = layers.occupancy == OBSTACLE
            steep = tl["support"].astype(bool) & ~tl["traversable"].astype(bool) & ~obstacle
            cost[steep] = np.maximum(cost[steep], np.float32(cc.untraversable_cost))
        return cost


class IPlannerRecipeModel:
    """Cost model ``iplanner``: iPlanner's own cost recipe (:func:`iplanner_recipe_cost`) on
    iPlanner's grid (not the ``iplanner`` source type, goal mode or export format)."""

    name = "iplanner"
    description = "iPlanner's cost recipe, on iPlanner's grid"
    collision_cost = 0.5  # iPlanner's own threshold

    def fusion_voxel_m(self, resolution_m: float) -> float:
        return 0.9 * resolution_m  # iPlanner fuses its cloud at 0.9 x its map voxel

    def build(self, inputs: CostInputs) -> CostPlan:
        cc = inputs.cfg.cost
        obs = iplanner_recipe_obstacles(inputs.obstacle_pts, cc)
        inputs.lap("iplanner_obstacle_filter")
        if len(obs) == 0:
            raise DataError("no obstacle points left after outlier removal")
        grid = iplanner_recipe_grid(obs[:, :2], cc)
        # The recipe needs only the points, so it runs on a second thread while this one
        # builds the occupancy and the signed distance on its grid (scipy's filters and EDT
        # release the GIL): 0.05-0.06 s less of a 300-frame map build on two cores.
        job = in_background(
            iplanner_recipe_cost, obs, inputs.ground_pts, cc, True, name="ipmap-iplanner-cost"
        )

        def cost(layers: CostLayers) -> np.ndarray:
            ip = job.result()
            assert ip.grid.shape == grid.shape  # the same function of the same points
            return ip.cost

        return CostPlan(grid, cost)


COST_MODELS.register(ESDFCostModel())
COST_MODELS.register(IPlannerRecipeModel())
