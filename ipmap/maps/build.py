"""Point cloud -> CostMap: terrain analysis, occupancy, ESDF, ground height and cost."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ipmap import __version__
from ipmap._native import in_background
from ipmap.config import MapConfig, to_dict
from ipmap.errors import DataError, setting
from ipmap.geometry.bounds import column_bounds
from ipmap.maps.cost_models import CostInputs, CostLayers
from ipmap.maps.costmap import FREE, OBSTACLE, UNKNOWN, CostMap, Grid2D, grid_around
from ipmap.maps.esdf import distance_and_nearest, esdf_3d, signed_distance
from ipmap.maps.terrain import absolute_classes, absolute_result, analyse, classify
from ipmap.registry import COST_MODELS


def occupancy_grid(
    grid: Grid2D,
    obstacle_pts: np.ndarray,
    ground_pts: np.ndarray,
    min_obstacle_points: int = 1,
    obstacle_cells: np.ndarray | None = None,
    ground_cells: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(occupancy int8, obstacle point count per cell); ``*_cells``: the points' cells in
    ``grid`` when already known."""
    ij = grid.cell_of(obstacle_pts[:, :2]) if obstacle_cells is None else obstacle_cells
    ij = ij[grid.inside(ij)]
    counts = (
        np.bincount(ij[:, 0] * grid.shape[1] + ij[:, 1], minlength=grid.shape[0] * grid.shape[1])
        .reshape(grid.shape)
        .astype(np.int32)
    )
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


def build_cost_map(
    points: np.ndarray,
    cfg: MapConfig | None = None,
    base_heights: np.ndarray | None = None,
    voxel_coords: np.ndarray | None = None,
    voxel_m: float | None = None,
    trajectory_xyz: np.ndarray | None = None,
    metadata: dict | None = None,
) -> tuple[CostMap, dict]:
    """Build every layer from a world point cloud. Returns (map, summary with timings)."""
    cfg = cfg or MapConfig()
    cfg.validate()
    cc = cfg.cost
    model = COST_MODELS.get(cc.model)  # before the work: a bad name fails at once
    pts = np.asarray(points, dtype=np.float64)
    finite = np.isfinite(pts[:, 0] + pts[:, 1] + pts[:, 2])  # one pass, not a row reduction
    if not finite.all():
        pts = pts[finite]
    if len(pts) == 0:
        raise DataError("the point cloud is empty (or all points are invalid)")
    tm = MapTimings()
    t = time.perf_counter()
    # Terrain analysis runs on a grid over all the data.
    data_grid = grid_around(*column_bounds(pts, 2), cc.resolution_m, cc.clear_distance_m)
    traj_xy = None if trajectory_xyz is None else np.asarray(trajectory_xyz)[:, :2]
    elevation = None
    if cfg.terrain.mode == "absolute":
        # iPlanner's rule classifies points by height alone, so the elevation map (slope,
        # step, traversability: layers of the map, not inputs to the classes) is analysed on
        # a second thread while the cost model filters the obstacles: 0.05-0.07 s less of a
        # 300-frame build on two cores, the same layers.
        cells = data_grid.cell_of(pts)
        obstacle, ground = absolute_classes(pts[:, 2], cfg.terrain, base_heights)
        elevation = in_background(
            analyse, pts, data_grid, cfg.terrain, cells, traj_xy, name="ipmap-elevation"
        )
        obstacle_pts, ground_pts = pts[obstacle], pts[ground]
    else:
        terr = classify(pts, data_grid, cfg.terrain, base_heights, traj_xy)
        obstacle_pts, ground_pts = pts[terr.obstacle], pts[terr.ground]
    if len(obstacle_pts) == 0:
        low = (
            "the ground band"
            if cfg.terrain.mode == "absolute"
            else f"{cfg.terrain.obstacle_height_m} m above ground"
        )
        raise DataError(
            f"no obstacle points ({cfg.terrain.mode} terrain: nothing between {low} and the "
            f"robot height): check the frame's z axis and {setting('robot_height_m')}"
        )
    if len(ground_pts) == 0:
        raise DataError(f"no ground points ({cfg.terrain.mode} terrain: is z up?)")
    t = tm.lap("terrain", t)

    def lap(name: str) -> None:
        nonlocal t
        t = tm.lap(name, t)

    plan = model.build(CostInputs(obstacle_pts, ground_pts, data_grid, cfg, lap))
    if elevation is not None:
        terr = absolute_result(obstacle, ground, pts[:, 2], cells, data_grid, elevation.result())
        lap("elevation_map")
    grid = plan.grid
    same = grid is data_grid  # then the terrain's cells are this grid's cells
    tl = {
        "ground_height": terr.ground_height,
        "slope": terr.slope,
        "step": terr.step,
        "traversable": terr.traversable,
        "support": terr.support,
        "edge": terr.edge,
        "edge_offset": terr.edge_offset,
    }
    if not same:
        near = _nearest_cells(data_grid, grid)  # once for all the layers
        tl = {k: _resample_ground(v, data_grid, grid, near) for k, v in tl.items()}
    # the obstacle points' cells, shared by the occupancy and the surface offsets
    obstacle_cells = terr.cells[terr.obstacle] if same else grid.cell_of(obstacle_pts[:, :2])
    occ, counts = occupancy_grid(
        grid,
        obstacle_pts,
        ground_pts,
        cc.min_obstacle_points,
        obstacle_cells,
        terr.cells[terr.ground] if same else None,
    )
    sensed = occ == OBSTACLE
    # obstacle points up to 0.15 m above the obstacle threshold: the foot of each face
    band_lo = (
        cfg.terrain.ground_band_m
        if cfg.terrain.mode == "absolute"
        else cfg.terrain.obstacle_height_m
    )
    foot = terr.height_above_ground[terr.obstacle] < band_lo + 0.15
    surface = surface_offsets(grid, obstacle_pts, counts, sensed, obstacle_cells, foot)
    edge_only = tl["edge"] & ~sensed
    surface[edge_only] = tl["edge_offset"][edge_only]
    occ[tl["edge"]] = OBSTACLE
    enclosed, hidden = solid_interiors(occ, grid.resolution_m)
    occ[enclosed] = OBSTACLE
    t = tm.lap("occupancy", t)
    obstacle = occ == OBSTACLE
    sdf = signed_distance(obstacle, grid.resolution_m, surface, obstacle | hidden)
    t = tm.lap("esdf_2d", t)
    cost = plan.cost(CostLayers(grid, occ, sdf, tl, cfg))
    t = tm.lap("cost", t)
    cm = CostMap(
        grid,
        {
            "occupancy": occ,
            "esdf": sdf,
            "ground_height": tl["ground_height"],
            "cost": cost,
            "obstacle_points": counts,
            "slope": np.nan_to_num(tl["slope"], nan=0.0).astype(np.float32),
            "step": tl["step"].astype(np.float32),
            "traversable": tl["traversable"].astype(np.uint8),
        },
        frame=cfg.frame,
    )
    if cfg.esdf_3d:
        vm = (
            voxel_m
            if voxel_coords is not None and voxel_m is not None
            else (cfg.esdf_3d_voxel_m or cc.resolution_m)
        )
        margin = cfg.esdf_3d_margin_m
        lo, hi = column_bounds(pts)
        inside_fn = _solid_columns(grid, tl["ground_height"], enclosed | hidden, sensed, pts, vm)
        cm.esdf3d, cm.esdf3d_origin = esdf_3d(
            None, vm, lo - margin, hi + margin, points=pts, inside_fn=inside_fn
        )
        cm.esdf3d_voxel_m = vm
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
        "cells_obstacle_free_unknown": [
            int((occ == OBSTACLE).sum()),
            int((occ == FREE).sum()),
            int((occ == UNKNOWN).sum()),
        ],
        "cells_enclosed_solid": int(enclosed.sum()),
        "cells_traversable": int(np.count_nonzero(tl["traversable"])),
        "cost_model": model.name,
        "terrain": cfg.terrain.mode,
        "stage_seconds": tm.seconds,
    }
    # Timings stay out of the file: the same input and config give a byte-identical map.
    cm.metadata["summary"] = {k: v for k, v in summary.items() if k != "stage_seconds"}
    return cm, summary


def surface_offsets(
    grid: Grid2D,
    obstacle_pts: np.ndarray,
    counts: np.ndarray,
    obstacle: np.ndarray,
    cells: np.ndarray | None = None,
    near_ground: np.ndarray | None = None,
) -> np.ndarray:
    """(nx, ny, 2): where the fused surface lies inside each obstacle cell, in cells from its
    centre: the mean position of its points, of those ``near_ground`` when it has any (the
    foot of a face is on the footprint's outline; an object's top seen from above is
    inside it)."""
    ij = grid.cell_of(obstacle_pts[:, :2]) if cells is None else cells
    ok = grid.inside(ij)
    ij = ij[ok]
    n = grid.shape[0] * grid.shape[1]
    lin = ij[:, 0] * grid.shape[1] + ij[:, 1]
    xy = grid.world_to_cell(obstacle_pts[ok, :2]) - ij
    w = np.ones(len(lin)) if near_ground is None else near_ground[ok].astype(np.float64)
    c_low = np.bincount(lin, weights=w, minlength=n)
    c_all = np.maximum(counts.ravel(), 1).astype(np.float64)
    use_low = c_low > 0
    off = np.zeros((n, 2), np.float32)
    for a in range(2):
        s_low = np.bincount(lin, weights=xy[:, a] * w, minlength=n)
        s_all = np.bincount(lin, weights=xy[:, a], minlength=n)
        off[:, a] = np.where(use_low, s_low / np.maximum(c_low, 1e-12), s_all / c_all)
    off = np.clip(off, -0.5, 0.5).reshape(grid.shape + (2,))
    off[~obstacle] = 0.0
    return off


def solid_interiors(
    occ: np.ndarray,
    res: float,
    object_max_m: float = 4.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(enclosed, hidden) unobserved cells.

    enclosed: pieces of unknown space bounded by obstacle cells only (not touching observed
    free space or the map border): the sensor saw every side of what is inside, so it is
    solid. hidden: unknown cells behind a seen surface, where a solid's inside would be:
    those whose nearest observed cell is an obstacle cell, and those inside the smallest
    rotated rectangle around each object's observed faces (an object: connected obstacle
    cells at most ``object_max_m`` across; a box seen on two sides spans its whole
    footprint). Like ESDF planners that treat unknown as occupied, the signed distance counts
    hidden cells as inside, while the occupancy layer keeps them unknown (map edges and
    shadows stay distinguishable from solid).
    """

    unknown = occ == UNKNOWN
    lab, n = ndimage.label(unknown)
    open_ = np.zeros(n + 1, bool)
    open_[0] = True
    for border in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        open_[border] = True
    near_free = ndimage.binary_dilation(occ == FREE) & unknown
    open_[lab[near_free]] = True
    enclosed = ~open_[lab]
    observed = ~unknown
    if not observed.any():
        return enclosed, np.zeros_like(unknown)
    _, near = distance_and_nearest(observed)
    hidden = unknown & ~enclosed & (occ.ravel()[near].reshape(occ.shape) == OBSTACLE)
    hidden |= unknown & ~enclosed & _object_rectangles(occ, object_max_m / res)
    return enclosed, hidden


_ANGLES = np.deg2rad(np.arange(0.0, 90.0, 3.0))
#: rotation matrices of the candidate rectangle orientations, side by side (2, 2 * angles)
_ROT = np.concatenate([[[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]] for a in _ANGLES], axis=1)


def _object_rectangles(occ: np.ndarray, max_cells: float) -> np.ndarray:
    """Cells inside the minimum-area rectangle of each object's observed faces.

    An object: connected obstacle cells, joined with other such pieces when the line between
    their centres crosses only unknown cells (two faces of one box seen from two sides, its
    inside unseen between them), at most ``max_cells`` across. One OpenCV call per object.
    """
    import cv2

    obstacle = occ == OBSTACLE
    lab, n = ndimage.label(obstacle, structure=np.ones((3, 3), bool))
    slices = ndimage.find_objects(lab)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    # pieces of one or two cells are noise or a pillar's sliver: they do not outline a solid
    keep = [
        k
        for k, sl in enumerate(slices, start=1)
        if max(sl[0].stop - sl[0].start, sl[1].stop - sl[1].start) <= max_cells and sizes[k] >= 3
    ]
    if not keep:
        return np.zeros(obstacle.shape, bool)
    cells = {
        k: np.argwhere(lab[slices[k - 1]] == k) + [slices[k - 1][0].start, slices[k - 1][1].start]
        for k in keep
    }
    K = np.array(keep)
    centre = np.array([cells[k].mean(axis=0) for k in keep])
    lo = np.array([[slices[k - 1][0].start, slices[k - 1][1].start] for k in keep])
    hi = np.array([[slices[k - 1][0].stop, slices[k - 1][1].stop] for k in keep]) - 1
    # candidate pairs: together no larger than an object (one vectorised test for all)
    span = (np.maximum(hi[:, None], hi[None]) - np.minimum(lo[:, None], lo[None])).max(-1)
    ia, ib = np.nonzero(np.triu(span <= max_cells, 1))
    parent = {k: k for k in keep}

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    # the line between the two centres, sampled at half-cell steps for every pair at once
    # (in chunks, so that memory stays bounded on noisy maps with many small pieces)
    m = int(np.ceil(max_cells)) * 2 + 2
    t = np.linspace(0.0, 1.0, m)[None, :, None]
    for s0 in range(0, len(ia), 20000):
        a, b = ia[s0 : s0 + 20000], ib[s0 : s0 + 20000]
        line = np.rint(centre[a][:, None] + t * (centre[b] - centre[a])[:, None]).astype(np.int64)
        v = occ[line[..., 0], line[..., 1]]
        lv = lab[line[..., 0], line[..., 1]]
        clear = np.all((v == UNKNOWN) | (lv == K[a][:, None]) | (lv == K[b][:, None]), axis=1)
        for x, y in zip(K[a][clear], K[b][clear], strict=True):
            parent[root(int(y))] = root(int(x))
    groups: dict[int, list[np.ndarray]] = {}
    for k in keep:
        groups.setdefault(root(k), []).append(cells[k])
    out = np.zeros(obstacle.shape, np.uint8)
    for parts in groups.values():
        c = np.concatenate(parts).astype(np.float64)
        ext = c.max(axis=0) - c.min(axis=0)
        if ext.max() > max_cells or ext.min() < 1:
            continue
        # The rectangle's orientation is the one that puts the observed faces on its sides
        # (most cells within 1.5 cells of them; the smaller area on ties), so that a box
        # seen on two sides fills its footprint.
        q = c @ _ROT  # (n, 2 * angles): both rotated coordinates for every angle at once
        q0, q1 = q.min(axis=0), q.max(axis=0)
        near_side = np.minimum(q - q0, q1 - q) <= 1.5
        score = (near_side[:, 0::2] | near_side[:, 1::2]).mean(axis=0)
        area = (q1 - q0)[0::2] * (q1 - q0)[1::2]
        k = np.lexsort((area, -score))[0]
        R = _ROT[:, 2 * k : 2 * k + 2]
        a0, a1 = q0[2 * k : 2 * k + 2], q1[2 * k : 2 * k + 2]
        corners = np.array([[a0[0], a0[1]], [a1[0], a0[1]], [a1[0], a1[1]], [a0[0], a1[1]]])
        box = corners @ R.T
        cv2.fillConvexPoly(out, np.round(box[:, ::-1]).astype(np.int32), 1)
    return out.astype(bool)


def _column_tops(
    grid: Grid2D, points: np.ndarray, cells_mask: np.ndarray, gap_m: float = 0.3
) -> np.ndarray:
    """Per cell of ``cells_mask``: the top of the lowest vertically connected run of points
    (no gap over ``gap_m``), i.e. how high the object standing there reaches, not a ceiling
    above it; -inf elsewhere."""
    ij = grid.cell_of(points[:, :2])
    ok = grid.inside(ij)
    ok[ok] = cells_mask[ij[ok, 0], ij[ok, 1]]
    lin = ij[ok, 0] * grid.shape[1] + ij[ok, 1]
    z = points[ok, 2]
    top = np.full(grid.shape[0] * grid.shape[1], -np.inf)
    if len(z) == 0:
        return top.reshape(grid.shape)
    order = np.lexsort((z, lin))
    lin, z = lin[order], z[order]
    new = np.concatenate(([True], lin[1:] != lin[:-1]))
    brk = np.flatnonzero(new | np.concatenate(([True], np.diff(z) > gap_m)))
    starts = np.flatnonzero(new)
    nxt = np.searchsorted(brk, starts, side="right")
    end = np.where(nxt < len(brk), brk[np.minimum(nxt, len(brk) - 1)], len(z)) - 1
    top[lin[starts]] = z[end]
    return top.reshape(grid.shape)


def _solid_columns(
    grid: Grid2D,
    ground: np.ndarray,
    inside2d: np.ndarray,
    sensed: np.ndarray,
    points: np.ndarray,
    voxel_m: float,
):
    """The 3-D ESDF's solid voxels: below the ground, and in the columns the 2-D map infers
    solid (``inside2d``: unobserved cells inside obstacles) from the ground up to the top of
    the nearest sensed obstacle."""

    # the height an object reaches: the highest top among its faces nearby (a face seen at a
    # grazing angle only shows its foot)
    top = ndimage.maximum_filter(
        _column_tops(grid, points, sensed), size=2 * int(round(0.5 / grid.resolution_m)) + 1
    )
    if sensed.any():
        _, near = distance_and_nearest(sensed)
        top = top.ravel()[near].reshape(grid.shape)
    interior = inside2d & ~sensed

    def inside_fn(origin: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
        xs = origin[0] + np.arange(shape[0]) * voxel_m
        ys = origin[1] + np.arange(shape[1]) * voxel_m
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        cij = grid.cell_of(np.stack([X, Y], -1))
        cij[..., 0] = np.clip(cij[..., 0], 0, grid.shape[0] - 1)
        cij[..., 1] = np.clip(cij[..., 1], 0, grid.shape[1] - 1)
        g = ground[cij[..., 0], cij[..., 1]][..., None]
        t = top[cij[..., 0], cij[..., 1]][..., None]
        col = interior[cij[..., 0], cij[..., 1]][..., None]
        zc = (origin[2] + np.arange(shape[2]) * voxel_m)[None, None, :]
        return (zc < g - 0.5 * voxel_m) | (col & (zc <= t))

    return inside_fn


def _nearest_cells(src: Grid2D, dst: Grid2D) -> np.ndarray:
    """Flat index into ``src`` of the cell nearest each cell centre of ``dst`` (clipped)."""
    xs, ys = dst.cell_centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    ij = src.cell_of(np.stack([X, Y], -1))
    ij[..., 0] = np.clip(ij[..., 0], 0, src.shape[0] - 1)
    ij[..., 1] = np.clip(ij[..., 1], 0, src.shape[1] - 1)
    return ij[..., 0] * src.shape[1] + ij[..., 1]


def _resample_ground(
    height: np.ndarray, src: Grid2D, dst: Grid2D, near: np.ndarray | None = None
) -> np.ndarray:
    """Nearest-cell transfer of a layer between two grids of the same resolution
    (``near``: :func:`_nearest_cells`, when already known)."""
    near = _nearest_cells(src, dst) if near is None else near
    height = np.asarray(height)
    out = height.reshape(-1, *height.shape[2:])[near]
    return out.astype(np.float32) if out.dtype.kind == "f" else out
