"""Training pairs: a start frame and a goal position expressed in the start's planning frame.

The planning frame is the robot base (x forward, y left, z up) when the source knows it;
otherwise a gravity-aligned frame at the camera centre, heading along the camera's view
direction projected onto the ground plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ipmap.errors import DataError
from ipmap.geometry.transforms import invert
from ipmap.maps.costmap import FREE, CostMap
from ipmap.registry import COST_MODELS


@dataclass
class Goals:
    start_frame: np.ndarray
    """(M,) frame index of each sample's start."""
    goal_frame: np.ndarray
    """(M,) frame whose pose is the goal (``-1`` for goals sampled on the map)."""
    goal_world: np.ndarray
    """(M, 3) goal position in the world frame."""
    goal_start: np.ndarray
    """(M, 3) goal position in the start's planning frame."""
    dropped: dict
    """Candidate samples left out, by reason."""


def heading_frames(T_world_cam: np.ndarray) -> np.ndarray:
    """Gravity-aligned frames at the camera centres, x along the horizontal view direction."""
    fwd = T_world_cam[:, :3, 2].copy()
    fwd[:, 2] = 0.0
    norm = np.linalg.norm(fwd, axis=1, keepdims=True)
    # Looking straight down/up has no heading: use the camera's up-image direction instead.
    alt = -T_world_cam[:, :3, 1].copy()
    alt[:, 2] = 0.0
    fwd = np.where(norm > 1e-6, fwd, alt)
    fwd /= np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-12)
    z = np.broadcast_to([0.0, 0.0, 1.0], fwd.shape)
    y = np.cross(z, fwd)
    T = np.zeros_like(T_world_cam)
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = fwd, y, z
    T[:, :3, 3] = T_world_cam[:, :3, 3]
    T[:, 3, 3] = 1.0
    return T


def in_frame(T_world_start: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    """World points (M, 3) expressed in the frames (M, 4, 4)."""
    T_inv = invert(T_world_start)
    return np.einsum("mij,mj->mi", T_inv[:, :3, :3], p_world) + T_inv[:, :3, 3]


def lookahead_goals(T_world_plan: np.ndarray, lookaheads: tuple[int, ...]) -> Goals:
    """Goal mode ``iplanner``, iPlanner's scheme: for each frame i and look-ahead a, the goal
    is the position of frame min(i + a, N - 1) in frame i. Pairs whose goal is the start
    itself (the last frame) carry no direction and are left out."""
    n = len(T_world_plan)
    start = np.repeat(np.arange(n), len(lookaheads))
    goal = np.minimum(start + np.tile(np.asarray(lookaheads), n), n - 1)
    keep = goal != start
    dropped = {"goal is the start frame (end of the trajectory)": int((~keep).sum())}
    start, goal = start[keep], goal[keep]
    p_world = T_world_plan[goal, :3, 3]
    return Goals(
        start,
        goal,
        p_world,
        in_frame(T_world_plan[start], p_world),
        {k: v for k, v in dropped.items() if v},
    )


def costmap_goals(
    T_world_plan: np.ndarray,
    cm: CostMap,
    robot_radius_m: float,
    distance_m: tuple[float, float],
    per_frame: int,
    max_bearing_deg: float,
    rng: np.random.Generator,
    tries: int = 32,
    max_cost: float = np.inf,
) -> Goals:
    """Goals sampled on the map around each start: distance uniform in ``distance_m``, bearing
    within ``max_bearing_deg`` of the heading, accepted on observed free cells at least
    ``robot_radius_m`` from obstacles whose cost is below ``max_cost`` (so that reaching the
    goal never forces a collision, e.g. right next to unobserved space). Starts inside the
    inflated obstacles (or above ``max_cost``) are left out."""
    xy0 = T_world_plan[:, :2, 3]
    esdf_start = cm.sample("esdf", xy0, outside=-np.inf)
    ok_start = (esdf_start > robot_radius_m) & (cm.sample("cost", xy0, outside=np.inf) < max_cost)
    dropped = {}
    if (~ok_start).any():
        dropped["start inside the inflated obstacles, near unobserved space or off the map"] = (
            int((~ok_start).sum()) * per_frame
        )
    starts = np.flatnonzero(ok_start)
    heading = np.arctan2(T_world_plan[starts, 1, 0], T_world_plan[starts, 0, 0])
    shape = (len(starts), per_frame, tries)
    d = rng.uniform(distance_m[0], distance_m[1], shape)
    b = np.radians(max_bearing_deg) * rng.uniform(-1.0, 1.0, shape)
    ang = heading[:, None, None] + b
    gx = xy0[starts, 0, None, None] + d * np.cos(ang)
    gy = xy0[starts, 1, None, None] + d * np.sin(ang)
    gxy = np.stack([gx, gy], -1)
    good = (
        (cm.sample("esdf", gxy, outside=-np.inf) > robot_radius_m)
        & (cm.lookup("occupancy", gxy, outside=-1) == FREE)
        & (cm.sample("cost", gxy, outside=np.inf) < max_cost)
    )
    found = good.any(axis=2)
    first = good.argmax(axis=2)
    if (~found).any():
        dropped["no free observed goal found"] = int((~found).sum())
    si, k = np.nonzero(found)
    pick = first[si, k]
    goal_xy = gxy[si, k, pick]
    start = starts[si]
    # Keep the start's height above ground at the goal (ramps, stairs).
    g0 = cm.sample("ground_height", xy0[start], outside=np.nan)
    g1 = cm.sample("ground_height", goal_xy, outside=np.nan)
    above = T_world_plan[start, 2, 3] - np.nan_to_num(g0, nan=0.0)
    z = np.where(np.isfinite(g1), g1, np.nan_to_num(g0, nan=0.0)) + above
    p_world = np.column_stack([goal_xy, z])
    if len(start) == 0:
        raise DataError(
            "no costmap goal could be placed: every start is inside the inflated "
            "obstacles or no free observed cell lies at the goal distances"
        )
    return Goals(
        start,
        np.full(len(start), -1, np.int64),
        p_world,
        in_frame(T_world_plan[start], p_world),
        dropped,
    )


def collision_cost(cm: CostMap) -> float:
    """The cost above which a point counts as a collision on this map: its cost model's
    :attr:`~ipmap.registry.CostModel.collision_cost` (1.0 for esdf maps, the cost at the
    robot radius; 0.5 for iplanner maps, iPlanner's own threshold). A map of a model not
    registered here gets 1.0."""
    model = COST_MODELS.find(cm.setting("cost", "model", "esdf"))
    return 1.0 if model is None else float(model.collision_cost)


__all__ = [
    "Goals",
    "collision_cost",
    "costmap_goals",
    "heading_frames",
    "in_frame",
    "lookahead_goals",
]
