"""Point cloud -> CostMap: terrain analysis, occupancy, ESDF, ground height and cost."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ipmap import __version__
from ipmap.config import check_ranges, to_dict
from ipmap.cost_models import CostConfig, esdf_cost, iplanner_cost, iplanner_prepare_obstacles
from ipmap.costmap import FREE, OBSTACLE, UNKNOWN, CostMap, Grid2D, column_bounds, grid_around
from ipmap.errors import DataError
from ipmap.esdf import esdf_3d, signed_distance
from ipmap.terrain import TerrainConfig, classify


@dataclass
class MapConfig:
    """Everything that shapes a cost map."""

    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    esdf_3d: bool = False
    """Also compute the 3-D signed distance over the fused voxel grid."""
    esdf_3d_voxel_m: float | None = None
    """3-D ESDF voxel size (default: the 2-D resolution)."""
    esdf_3d_margin_m: float = 0.5
    """3-D ESDF volume = cloud bounds grown by this."""
    frame: str = "world"
    """Name of the frame the map is expressed in (recorded in map.h5)."""


def occupancy_grid(grid: Grid2D, obstacle_pts: np.ndarray, ground_pts: np.ndarray,
                   min_obstacle_points: int = 1, obstacle_cells: np.ndarray | None = None,
                   ground_cells: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(occupancy int8, obstacle point count per cell); ``*_cells``: the points' cells in
    ``grid`` when already known."""
    ij = grid.cell_of(obstacle_pts[:, :2]) if obstacle_cells is None else obstacle_cells
    ij = ij[grid.inside(ij)]
    counts = np.bincount(ij[:, 0] * grid.shape[1] + ij[:, 1],
                         minlength=grid.shape[0] * grid.shape[1]
                         ).reshape(grid.shape).astype(np.int32)
    occ = np.full(grid.shape, UNKNOWN, dtype=np.int8)
    gij = grid.cell_of(ground_pts[:, :2]) if ground_cells is None else ground_cells
    gij = gij[grid.inside(gij)]
    occ[gij[:, 0], gij[:, 1]] = FREE
    occ[counts >= min_obstacle_points] = OBSTACLE
    return occ, counts


@dataclass
class MapTimings:
    seconds: dict[str, float] = field(default_factory=dict)

    def lap(self, name: str, t0: float) -> float:
        t = time.perf_counter()
        self.seconds[name] = round(t - t0, 4)
        return t


def build_cost_map(points: np.ndarray, cfg: MapConfig | None = None,
                   base_heights: np.ndarray | None = None,
                   voxel_coords: np.ndarray | None = None, voxel_m: float | None = None,
                   trajectory_xyz: np.ndarray | None = None,
                   metadata: dict | None = None) -> tuple[CostMap, dict]:
    """Build every layer from a world point cloud. Returns (map, summary with timings)."""
    cfg = cfg or MapConfig()
    check_ranges(cfg, "map config")
    cc = cfg.cost
    pts = np.asarray(points, dtype=np.float64)
    finite = np.isfinite(pts[:, 0] + pts[:, 1] + pts[:, 2])  # one pass, not a row reduction
    if not finite.all():
        pts = pts[finite]
    if len(pts) == 0:
        raise DataError("the point cloud is empty (or all points are invalid)")
    tm = MapTimings()
    t = time.perf_counter()
    # Terrain analysis runs on a grid over all the data.
    data_grid = grid_around(*column_bounds(pts, 2), cc.resolution_m,
                            cc.clear_distance_m)
    terr = classify(pts, data_grid, cfg.terrain, base_heights)
    obstacle_pts, ground_pts = pts[terr.obstacle], pts[terr.ground]
    if len(obstacle_pts) == 0:
        low = ("the ground band" if cfg.terrain.mode == "absolute"
               else f"{cfg.terrain.obstacle_height_m} m above ground")
        raise DataError(
            f"no obstacle points ({cfg.terrain.mode} terrain: nothing between {low} and the "
            f"robot height): check the frame's z axis and --robot-height")
    if len(ground_pts) == 0:
        raise DataError(f"no ground points ({cfg.terrain.mode} terrain): is z up?")
    t = tm.lap("terrain", t)
    if cc.model == "iplanner":
        obs_f = iplanner_prepare_obstacles(obstacle_pts, cc)
        t = tm.lap("iplanner_obstacle_filter", t)
        ip = iplanner_cost(obs_f, ground_pts, cc, prepared=True)
        grid, cost = ip.grid, ip.cost
        ground_height = _resample_ground(terr.ground_height, data_grid, grid)
    elif cc.model == "esdf":
        grid = data_grid
        ground_height = terr.ground_height
        cost = None
    else:
        raise DataError(f"unknown cost model {cc.model!r} (iplanner or esdf)")
    if cc.model == "iplanner":
        t = tm.lap("iplanner_cost", t)
    same = grid is data_grid  # then the terrain's cells are this grid's cells
    occ, counts = occupancy_grid(
        grid, obstacle_pts, ground_pts, cc.min_obstacle_points,
        terr.cells[terr.obstacle] if same else None, terr.cells[terr.ground] if same else None)
    t = tm.lap("occupancy", t)
    sdf = signed_distance(occ == OBSTACLE, grid.resolution_m)
    t = tm.lap("esdf_2d", t)
    if cost is None:
        cost = esdf_cost(sdf, occ == UNKNOWN, cc)
    t = tm.lap("cost", t)
    cm = CostMap(grid, {"occupancy": occ, "esdf": sdf, "ground_height": ground_height,
                        "cost": cost, "obstacle_points": counts}, frame=cfg.frame)
    if cfg.esdf_3d:
        if voxel_coords is None or voxel_m is None:
            vm = cfg.esdf_3d_voxel_m or cc.resolution_m
            voxel_coords = np.unique(np.floor(pts / vm).astype(np.int64), axis=0)
            voxel_m = vm
        margin = cfg.esdf_3d_margin_m
        lo, hi = column_bounds(pts)
        cm.esdf3d, cm.esdf3d_origin = esdf_3d(voxel_coords, voxel_m, lo - margin, hi + margin)
        cm.esdf3d_voxel_m = voxel_m
        t = tm.lap("esdf_3d", t)
    cm.trajectory_xyz = trajectory_xyz
    cm.metadata = {"ipmap_version": __version__, "map_config": to_dict(cfg), **(metadata or {})}
    summary = {
        "grid_cells": f"{grid.shape[0]} x {grid.shape[1]}",
        "extent_m": f"{grid.extent_m[0]:.2f} x {grid.extent_m[1]:.2f}",
        "resolution_m": grid.resolution_m,
        "origin_xy_m": [round(float(v), 4) for v in grid.origin_xy],
        "points": int(len(pts)),
        "obstacle_points": int(len(obstacle_pts)),
        "ground_points": int(len(ground_pts)),
        "cells_obstacle_free_unknown": [int((occ == OBSTACLE).sum()), int((occ == FREE).sum()),
                                        int((occ == UNKNOWN).sum())],
        "cost_model": cc.model,
        "terrain": cfg.terrain.mode,
        "stage_seconds": tm.seconds,
    }
    # Timings stay out of the file: the same input and config give a byte-identical map.
    cm.metadata["summary"] = {k: v for k, v in summary.items() if k != "stage_seconds"}
    return cm, summary


def _resample_ground(height: np.ndarray, src: Grid2D, dst: Grid2D) -> np.ndarray:
    """Nearest-cell transfer of a layer between two grids of the same resolution."""
    xs, ys = dst.cell_centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    ij = src.cell_of(np.stack([X, Y], -1))
    ij[..., 0] = np.clip(ij[..., 0], 0, src.shape[0] - 1)
    ij[..., 1] = np.clip(ij[..., 1], 0, src.shape[1] - 1)
    return height[ij[..., 0], ij[..., 1]].astype(np.float32)
