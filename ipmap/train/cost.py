"""Differentiable cost map sampling at world points (one tensor per environment)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ipmap.maps.costmap import CostMap


class CostField:
    """The cost layer of one map as a tensor, sampled like ``CostMap.sample``.

    With ``descent_slope`` > 0 the cells costing ``collision_cost`` or more (inside the
    inflated obstacles, and unobserved space, e.g. the inside of a solid box) cost instead
    ``collision_cost + descent_slope * depth``, their depth (metres) into that region: a
    map's cost is flat on unobserved cells and peaks at the observed surfaces, so a path
    through the middle of a box gets no gradient at all and one near its wall is pulled
    inwards; rising with the depth, the cost pushes every point out the shortest way."""

    def __init__(
        self,
        cm: CostMap,
        device,
        mode: str = "bilinear",
        descent_slope: float = 0.0,
        collision_cost: float = 1.0,
    ):
        cost = np.asarray(cm.layer("cost"), dtype=np.float32)
        if descent_slope > 0:
            cost = descent_cost(cost, cm.grid.resolution_m, descent_slope, collision_cost)
        self.nx, self.ny = cost.shape
        self.tensor = torch.as_tensor(cost, device=device)[None, None]  # (1, 1, nx, ny)
        self.origin = torch.as_tensor(cm.grid.origin_xy, dtype=torch.float32, device=device)
        self.res = float(cm.grid.resolution_m)
        self.mode = mode

    def sample(self, xy: torch.Tensor) -> torch.Tensor:
        """Cost at world points ``xy`` (..., 2); the map's border value outside it."""
        shape = xy.shape[:-1]
        c = (xy.reshape(-1, 2) - self.origin) / self.res  # continuous cell (ix, iy)
        # grid_sample: last dim is (column = iy, row = ix), align_corners maps -1/1 to the
        # centres of the first/last cells, as CostMap.sample does.
        gx = 2.0 * c[:, 1] / max(self.ny - 1, 1) - 1.0
        gy = 2.0 * c[:, 0] / max(self.nx - 1, 1) - 1.0
        grid = torch.stack((gx, gy), dim=-1).view(1, 1, -1, 2)
        v = F.grid_sample(
            self.tensor, grid, mode=self.mode, padding_mode="border", align_corners=True
        )
        return v.view(shape)


def descent_cost(cost: np.ndarray, res_m: float, slope: float, collision_cost: float) -> np.ndarray:
    """``cost`` with the cells at or above ``collision_cost`` replaced by ``collision_cost``
    plus ``slope`` times their distance to the nearest cell below it (half a cell counts for
    the boundary cells, so that the cost rises on entering the region)."""
    from scipy import ndimage

    bad = cost >= collision_cost
    if not bad.any() or bad.all():
        return cost
    depth = ndimage.distance_transform_edt(bad) * res_m - 0.5 * res_m
    return np.where(bad, collision_cost + slope * depth, cost).astype(np.float32)


def to_world(T_world_base: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Points (B, T, 3) in each sample's planning frame -> world (B, T, 3)."""
    R = T_world_base[:, :3, :3]
    t = T_world_base[:, :3, 3]
    return torch.einsum("bij,btj->bti", R, points) + t[:, None, :]


__all__ = ["CostField", "descent_cost", "to_world"]
