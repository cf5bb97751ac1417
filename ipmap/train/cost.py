"""Differentiable cost map sampling at world points (one tensor per environment)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ipmap.costmap import CostMap


class CostField:
    """The cost layer of one map as a tensor, sampled like ``CostMap.sample``."""

    def __init__(self, cm: CostMap, device, mode: str = "bilinear"):
        cost = np.asarray(cm.layer("cost"), dtype=np.float32)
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
        v = F.grid_sample(self.tensor, grid, mode=self.mode, padding_mode="border",
                          align_corners=True)
        return v.view(shape)


def to_world(T_world_base: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Points (B, T, 3) in each sample's planning frame -> world (B, T, 3)."""
    R = T_world_base[:, :3, :3]
    t = T_world_base[:, :3, 3]
    return torch.einsum("bij,btj->bti", R, points) + t[:, None, :]


__all__ = ["CostField", "to_world"]
