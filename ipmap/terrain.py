"""Terrain analysis: an elevation map with geometric traversability, and which points are
obstacles, which are ground.

Two modes:

* ``absolute`` is iPlanner's rule: obstacle if ``ground_band < z < 1.5 h``, ground if
  ``|z| < ground_band``, with ``h`` the mean height of the robot base. It assumes the world
  z = 0 plane is the floor.
* ``relative`` (default) builds an elevation map, as elevation-mapping tools do (ETH's
  elevation_mapping and grid_map filters are the references), and classifies each point by
  its height above the *local* support surface:

  1. support elevation per cell: a low quantile of the z of its points;
  2. the support surface is what a robot can stand on: cells linked to their 4-neighbours
     by height differences of at most ``max_step_m`` (unobserved gaps up to
     ``gap_bridge_m`` are bridged), in the connected pieces that hold the trajectory (or,
     without one, the largest piece), plus pieces elsewhere that lie at the height of that
     ground (floor seen behind an obstacle). Isolated patches (object tops, platforms not
     reached by a ramp, overhangs seen without the floor below) are not ground: they take
     the elevation of the nearest support cell, so what stands on that ground is measured
     from it;
  3. slope: the least-squares plane over the robot's footprint (a square of half-width
     ``footprint_radius_m``, from box-filtered moments); step: the largest height difference
     of support cells within the footprint. A support cell is traversable when its slope is
     at most ``max_slope_rad`` and its step at most ``max_step_m``; cells the trajectory
     passed are traversable;
  4. obstacle edges: the upper cell of a height jump larger than ``max_step_m`` between
     neighbours (a riser, a drop-off's lip), when the upper cell is support or the jump is
     lower than the robot (a higher jump to a non-support cell is an overhang);
  5. a point is an obstacle when ``obstacle_height < z - ground < robot_height``.

  ``max_step_m`` defaults to ``obstacle_height_m`` (0.2 m): a step that high is what the
  point rule already lets a robot drive over, so the two rules agree; ``max_slope_rad``
  0.35 (20 degrees) is about what wheeled indoor bases and legged robots climb.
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
    """``relative`` (elevation map, default) or ``absolute`` (iPlanner's rule)."""
    obstacle_height_m: float = 0.2
    """relative: points higher than this above local ground are obstacles ..."""
    robot_height_m: float = 0.7
    """... up to this height; higher points (ceilings, overhangs) are not obstacles."""
    ground_quantile: float = 0.1
    """relative: the low quantile of z in a cell taken as its support elevation."""
    max_step_m: float = 0.2
    """relative: largest height difference the robot drives over (between neighbouring
    cells and within its footprint); larger risers and drop-offs are obstacle edges."""
    max_slope_rad: float = 0.35
    """relative: steepest support plane (over the footprint) that is traversable."""
    footprint_radius_m: float = 0.3
    """relative: half-width of the square footprint of the slope and step filters."""
    gap_bridge_m: float = 0.15
    """relative: unobserved gaps up to this wide do not split the support surface."""
    dropoff_search_m: float = 2.0
    """relative: a drop-off is found across up to this much unobserved ground below its lip
    (which the lip hides from a sensor above it)."""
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
    slope: np.ndarray | None = None
    """Grid: slope of the support plane over the footprint, radians (NaN: too few cells)."""
    step: np.ndarray | None = None
    """Grid: largest support height difference within the footprint, metres."""
    traversable: np.ndarray | None = None
    """Grid bool: support cell whose slope and step are within the limits."""
    support: np.ndarray | None = None
    """Grid bool: observed cell of the support surface."""
    edge: np.ndarray | None = None
    """Grid bool: upper cell of a riser or drop-off higher than max_step (relative mode)."""
    edge_offset: np.ndarray | None = None
    """Grid (nx, ny, 2): where in an edge cell the edge lies, in cells from its centre."""


def _cell_low_quantile(ij: np.ndarray, z: np.ndarray, shape: tuple[int, int],
                       q: float, span_m: float | None = None):
    """Per-cell q-quantile of z (NaN for empty cells), vectorised with one integer sort;
    with ``span_m``, also the highest z below that quantile + span_m (a riser's top).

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
    mask = (1 << bits) - 1
    out[cell[starts]] = (keys[pick] & mask) / 1000.0 + z0
    if span_m is None:
        return out.reshape(shape)
    limit = np.minimum((keys[pick] & mask) + int(round(span_m * 1000.0)), mask)
    last = np.searchsorted(keys, (cell[starts] << bits) | limit, side="right") - 1
    top = np.full(shape[0] * shape[1], np.nan)
    top[cell[starts]] = (keys[last] & mask) / 1000.0 + z0
    return out.reshape(shape), top.reshape(shape)


def _nearest_fill(values: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values of the nearest ``mask`` cell everywhere, distance to it in cells)."""
    from ipmap.esdf import distance_and_nearest

    dist, near = distance_and_nearest(mask)
    return values.ravel()[near].reshape(values.shape), dist


def _support_surface(low: np.ndarray, observed: np.ndarray, seeds: np.ndarray,
                     cfg: TerrainConfig, res: float) -> np.ndarray:
    """Observed cells of the support surface (see the module docstring, step 2), among
    ``observed``: cells without a wall in them."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nx, ny = low.shape
    filled, dist = _nearest_fill(low, observed)
    linkable = dist <= cfg.gap_bridge_m / res
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols = [], []
    for a, b in (((slice(1, None), slice(None)), (slice(None, -1), slice(None))),
                 ((slice(None), slice(1, None)), (slice(None), slice(None, -1)))):
        ok = linkable[a] & linkable[b] & (np.abs(filled[a] - filled[b]) <= cfg.max_step_m)
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(nx * ny, nx * ny))
    _, label = connected_components(graph, directed=False)
    label = label.reshape(nx, ny)
    lab_obs = label[observed]
    counts = np.bincount(lab_obs, minlength=label.max() + 1)
    chosen = np.zeros(len(counts), bool)
    chosen[np.argmax(counts)] = True
    chosen[label[seeds]] = True
    support = observed & chosen[label]
    # Pieces cut off from the trajectory's ground but at its height are ground too.
    gs, _ = _nearest_fill(low, support)
    level = np.abs(low - gs) <= 0.5 * cfg.max_step_m
    at_level = np.bincount(lab_obs, weights=level[observed], minlength=len(counts))
    chosen |= at_level >= 0.5 * np.maximum(counts, 1)
    return observed & chosen[label]


def _plane_fit(ground: np.ndarray, support: np.ndarray, w: int,
               ) -> tuple[np.ndarray, np.ndarray]:
    """(gx, gy): gradient (m per cell) of the least-squares plane over the w x w window of
    support cells around each cell, from box-filtered moments; NaN where the window has too
    few cells or they lie on a line."""
    nx, ny = ground.shape
    wt = support.astype(np.float64)
    X = (np.arange(nx, dtype=np.float64) - nx / 2)[:, None] * np.ones((1, ny))
    Y = np.ones((nx, 1)) * (np.arange(ny, dtype=np.float64) - ny / 2)[None, :]
    z0 = float(np.mean(ground[support]))
    Z = np.where(support, ground - z0, 0.0)

    def box(a: np.ndarray) -> np.ndarray:
        return ndimage.uniform_filter(a, size=w, mode="constant", cval=0.0)

    s0 = box(wt)
    sx, sy, sz = box(wt * X), box(wt * Y), box(Z)
    sxx, syy, sxy = box(wt * X * X), box(wt * Y * Y), box(wt * X * Y)
    sxz, syz = box(X * Z), box(Y * Z)
    with np.errstate(divide="ignore", invalid="ignore"):
        cxx = sxx - sx * sx / s0
        cyy = syy - sy * sy / s0
        cxy = sxy - sx * sy / s0
        cxz = sxz - sx * sz / s0
        cyz = syz - sy * sz / s0
        det = cxx * cyy - cxy * cxy
        gx = (cyy * cxz - cxy * cyz) / det
        gy = (cxx * cyz - cxy * cxz) / det
    # a plane needs a spread of cells: a quarter of the window, not all in a line
    bad = (s0 < 0.25) | ~(det > 1e-3 * s0 * s0 * w**4)
    gx[bad] = np.nan
    gy[bad] = np.nan
    return gx, gy


def _footprint_geometry(ground: np.ndarray, support: np.ndarray, cfg: TerrainConfig,
                        res: float) -> tuple[np.ndarray, np.ndarray]:
    """(slope rad, step m) per cell over the square footprint, from support cells only."""
    w = 2 * max(1, int(round(cfg.footprint_radius_m / res))) + 1
    gx, gy = _plane_fit(ground, support, w)
    slope = np.arctan(np.hypot(gx, gy) / res)
    hi = ndimage.maximum_filter(np.where(support, ground, -np.inf), size=w, mode="nearest")
    lo = ndimage.minimum_filter(np.where(support, ground, np.inf), size=w, mode="nearest")
    step = np.where(np.isfinite(hi) & np.isfinite(lo), hi - lo, 0.0)
    return slope.astype(np.float32), step.astype(np.float32)


def _next_observed(observed: np.ndarray, axis: int, sgn: int) -> np.ndarray:
    """Index along ``axis`` of the nearest observed cell strictly beyond each cell in
    direction ``sgn`` (n or -1 when there is none)."""
    n = observed.shape[axis]
    pos = np.arange(n).reshape((-1, 1) if axis == 0 else (1, -1))
    pos = np.broadcast_to(pos, observed.shape)
    if sgn > 0:
        cand = np.where(observed, pos, n)
        nxt = np.minimum.accumulate(cand[::-1] if axis == 0 else cand[:, ::-1], axis=axis)
        nxt = nxt[::-1] if axis == 0 else nxt[:, ::-1]
        out = np.full(observed.shape, n)
        sl = (slice(None, -1), slice(None)) if axis == 0 else (slice(None), slice(None, -1))
        sh = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
    else:
        cand = np.where(observed, pos, -1)
        nxt = np.maximum.accumulate(cand, axis=axis)
        out = np.full(observed.shape, -1)
        sl = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
        sh = (slice(None, -1), slice(None)) if axis == 0 else (slice(None), slice(None, -1))
    out[sl] = nxt[sh]
    return out


def _edges(low: np.ndarray, top: np.ndarray, observed: np.ndarray, support: np.ndarray,
           step: np.ndarray, grad: tuple[np.ndarray, np.ndarray], cfg: TerrainConfig,
           res: float) -> tuple[np.ndarray, np.ndarray]:
    """(edge cells, offset (nx, ny, 2) of the edge inside them towards the lower side).

    The lower side of a drop-off is often hidden from a sensor on the upper side (the lip
    occludes the ground right below it), so each cell is compared with the next observed
    cell in each of the four directions, across up to ``dropoff_search_m`` of unobserved
    cells. A jump counts above ``max_step_m``, or above half of it where the footprint's
    step exceeds ``max_step_m`` (a flight of stairs: each riser alone is low, the flight is
    not). Across a gap, the descent the cell's own local slope (``grad``, m per cell)
    explains is not a jump: a ramp continues under the gap. A cell whose own points rise that
    much above its neighbour (``top``: its highest point within the robot's height of its
    support) holds the riser's face and is an edge too.
    """
    nx, ny = low.shape
    edge = np.zeros((nx, ny), bool)
    off = np.zeros((nx, ny, 2), np.float32)
    reach = max(1, int(round(cfg.dropoff_search_m / res)))
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    # one cell wider than the footprint, so that the flight's first riser is in it
    flight = ndimage.maximum_filter(step, size=3) > cfg.max_step_m
    limit = np.where(flight, 0.5 * cfg.max_step_m, cfg.max_step_m)
    for axis in (0, 1):
        for sgn in (1, -1):
            nxt = _next_observed(observed, axis, sgn)
            here = ii if axis == 0 else jj
            n = observed.shape[axis]
            ok = observed & (nxt >= 0) & (nxt < n) & (np.abs(nxt - here) <= reach)
            other = np.clip(nxt, 0, n - 1)
            lb = low[other, jj] if axis == 0 else low[ii, other]
            dist = np.abs(nxt - here)
            descent = np.maximum(0.0, -sgn * np.nan_to_num(grad[axis])) * (dist - 1)
            jump = np.where(ok, low - lb - descent, 0.0)
            e = ok & (jump > limit) & (support | (jump < cfg.robot_height_m))
            rise = np.where(ok & (dist == 1), top - lb, 0.0)
            face = ~e & (rise > limit) & (rise < cfg.robot_height_m)
            edge |= e | face
            off[..., axis] += np.where(e, 0.5 * sgn, 0.0).astype(np.float32)
    np.clip(off, -0.5, 0.5, out=off)
    return edge, off


def analyse(points: np.ndarray, grid: Grid2D, cfg: TerrainConfig, cells: np.ndarray | None = None,
            trajectory_xy: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The elevation map of a cloud: support elevation, support surface, slope, step,
    traversability and obstacle edges (grids), see the module docstring."""
    res = grid.resolution_m
    ij = grid.cell_of(points[:, :2]) if cells is None else cells
    ok = grid.inside(ij)
    if not ok.any():
        raise DataError("no points inside the map grid: cannot estimate the ground")
    low, top = _cell_low_quantile(ij[ok], points[ok, 2], grid.shape, cfg.ground_quantile,
                                  cfg.robot_height_m)
    observed = np.isfinite(low)
    seeds = np.zeros(grid.shape, bool)
    on_path = np.zeros(grid.shape, bool)
    if trajectory_xy is not None and len(trajectory_xy):
        tij = grid.cell_of(np.asarray(trajectory_xy)[:, :2])
        tij = tij[grid.inside(tij)]
        on_path[tij[:, 0], tij[:, 1]] = True
        # the floor right under a forward-looking camera is rarely seen: seed from the
        # nearest observed cell within a metre
        from ipmap.esdf import distance_and_nearest

        dist, near = distance_and_nearest(observed)
        lin = near[tij[:, 0], tij[:, 1]]
        lin = lin[dist[tij[:, 0], tij[:, 1]] <= 1.0 / res]
        seeds.ravel()[lin] = True
    # A cell holding a face higher than a step (a wall, a box's side) is not ground: its low
    # quantile would sit part-way up the face.
    flat = observed & (top - low <= cfg.max_step_m)
    support = _support_surface(low, flat, seeds, cfg, res)
    ground, _ = _nearest_fill(np.where(support, low, 0.0), support)
    slope, step = _footprint_geometry(ground, support, cfg, res)
    trav = support & ~(slope > cfg.max_slope_rad) & (step <= cfg.max_step_m)
    grad = _plane_fit(ground, support, 5)
    edge, off = _edges(low, top, observed, support, step, grad, cfg, res)
    edge &= ~on_path
    trav |= on_path
    return {"low": low, "observed": observed, "support": support, "ground": ground,
            "slope": slope, "step": step, "traversable": trav, "edge": edge,
            "edge_offset": off}


def classify(points: np.ndarray, grid: Grid2D, cfg: TerrainConfig,
             base_heights: np.ndarray | None = None,
             trajectory_xy: np.ndarray | None = None) -> TerrainResult:
    """Classify points into obstacle / ground (and neither: overhangs, noise below ground),
    with the elevation map's layers."""
    if len(points) == 0:
        raise DataError("the point cloud is empty: nothing to classify")
    z = points[:, 2]
    cells = grid.cell_of(points)
    if cfg.mode not in ("absolute", "relative"):
        raise DataError(f"unknown terrain mode {cfg.mode!r} (absolute or relative)")
    em = analyse(points, grid, cfg, cells, trajectory_xy)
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
        edge = np.zeros(grid.shape, bool)  # iPlanner's rule has no terrain edges
    else:
        ground_height = em["ground"]
        ix = np.clip(cells[:, 0], 0, grid.shape[0] - 1)
        iy = np.clip(cells[:, 1], 0, grid.shape[1] - 1)
        hag = z - ground_height[ix, iy]
        obstacle = (hag > cfg.obstacle_height_m) & (hag < cfg.robot_height_m)
        ground = np.abs(hag) <= cfg.obstacle_height_m
        edge = em["edge"]
    return TerrainResult(obstacle, ground, ground_height.astype(np.float32), hag, cells,
                         slope=em["slope"], step=em["step"], traversable=em["traversable"],
                         support=em["support"], edge=edge, edge_offset=em["edge_offset"])
