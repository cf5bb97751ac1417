"""The imperative loss: obstacle, goal, motion and fear terms of a batch of paths."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ipmap.train.cost import CostField, to_world


@dataclass
class PathCost:
    total: torch.Tensor
    obstacle: torch.Tensor
    goal: torch.Tensor
    motion: torch.Tensor
    fear: torch.Tensor
    collides: torch.Tensor
    """(B,) bool: some path point costs more than the collision threshold."""
    fear_label: torch.Tensor
    """(B,) float: a collision within the fear horizon."""
    point_cost: torch.Tensor
    """(B, T) cost at each path point."""


def sample_costs(fields: list[CostField], env_id: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Cost at world points (B, T, 2), each sample on its own environment's map."""
    out = torch.zeros(xy.shape[:2], dtype=xy.dtype, device=xy.device)
    for k in torch.unique(env_id).tolist():
        sel = env_id == k
        out[sel] = fields[k].sample(xy[sel])
    return out


def motion_cost(path: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """(B,) summed absolute deviation of the segment lengths from those of the straight line
    to the goal split into as many equal segments (metres), as in iPlanner's code: it asks for
    evenly spaced points and no more length than needed, and grows only linearly with a
    detour, so going around an obstacle stays cheaper than going through it."""
    seg = torch.linalg.norm(path[:, 1:] - path[:, :-1], dim=-1)
    desired = torch.linalg.norm(goal, dim=-1, keepdim=True) / seg.shape[1]
    return (seg - desired).abs().sum(dim=1)


def path_cost(
    path: torch.Tensor,
    fear: torch.Tensor,
    goal: torch.Tensor,
    T_world_base: torch.Tensor,
    env_id: torch.Tensor,
    fields: list[CostField],
    cfg,
) -> PathCost:
    """The loss of paths (B, T, 3) in the start planning frames, per sample. As in iPlanner's
    code the obstacle and motion terms are sums over the path's points, so a path that
    crosses an obstacle is pushed out however finely it is sampled."""
    world = to_world(T_world_base, path)
    c = sample_costs(fields, env_id, world[..., :2])
    obstacle = c.sum(dim=1)
    goal_term = torch.log1p(torch.linalg.norm(path[:, -1] - goal, dim=-1))
    motion = motion_cost(path, goal)
    arclen = torch.cat(
        [
            torch.zeros_like(c[:, :1]),
            torch.cumsum(torch.linalg.norm(path[:, 1:] - path[:, :-1], dim=-1), dim=1),
        ],
        dim=1,
    )
    hit = c > cfg.collision_cost
    label = (hit & (arclen <= cfg.fear_horizon_m)).any(dim=1).float().detach()
    fear_loss = F.binary_cross_entropy(fear.clamp(1e-6, 1 - 1e-6), label, reduction="none")
    total = (
        cfg.alpha * obstacle + cfg.delta * goal_term + cfg.gamma * motion + cfg.epsilon * fear_loss
    )
    return PathCost(total, obstacle, goal_term, motion, fear_loss, hit.any(dim=1), label, c)


__all__ = ["PathCost", "motion_cost", "path_cost", "sample_costs"]
