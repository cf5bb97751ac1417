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

import functools
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from scipy import ndimage

from ipmap import _native
from ipmap.config import TerrainConfig
from ipmap.errors import DataError
from ipmap.maps.costmap import Grid2D
from ipmap.maps.esdf import distance_and_nearest, numba_module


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
    cells: np.ndarray
    """(N, 2) each point's cell in the grid (may lie outside it)."""
    slope: np.ndarray
    """Grid: slope of the support plane over the footprint, radians (NaN: too few cells)."""
    step: np.ndarray
    """Grid: largest support height difference within the footprint, metres."""
    traversable: np.ndarray
    """Grid bool: support cell whose slope and step are within the limits."""
    support: np.ndarray
    """Grid bool: observed cell of the support surface."""
    edge: np.ndarray
    """Grid bool: upper cell of a riser or drop-off higher than max_step (relative mode)."""
    edge_offset: np.ndarray
    """Grid (nx, ny, 2): where in an edge cell the edge lies, in cells from its centre."""


def _cell_keys_py(ij, z, nx, ny, z0, bits, keys):
    """Per point: its cell's linear index above its height in whole millimetres over z0
    (rounded half to even, as numpy rounds); how many keys are not below the one before;
    -1 for a cell outside the grid or a height outside the bits."""
    ordered = 0
    for i in range(len(keys)):
        ci, cj = ij[i, 0], ij[i, 1]
        if ci < 0 or ci >= nx or cj < 0 or cj >= ny:
            return -1
        mm = np.rint((z[i] - z0) * 1000.0)
        if not mm >= 0.0 or mm >= float(1 << bits):
            return -1
        keys[i] = ((ci * ny + cj) << bits) | np.int64(mm)
        if i > 0 and keys[i] >= keys[i - 1]:
            ordered += 1
    return ordered


def _cell_quantiles_py(keys, bits, q, z0, span, out, top):
    """Per run of sorted keys (one cell): its q-quantile height in ``out``, and the highest
    height within ``span`` mm above that in ``top`` (when given)."""
    mask = (np.int64(1) << bits) - 1
    n = len(keys)
    start = 0
    while start < n:
        cell = keys[start] >> bits
        end = start + 1
        while end < n and (keys[end] >> bits) == cell:
            end += 1
        pick = start + np.int64(np.floor(q * float(end - start - 1)))
        low = keys[pick] & mask
        out[cell] = low / 1000.0 + z0
        if top is not None:
            limit = low + span
            best = low
            for k in range(pick, end):
                v = keys[k] & mask
                if v > limit:
                    break
                best = v
            top[cell] = best / 1000.0 + z0
        start = end


@functools.cache
def _kernels() -> SimpleNamespace:
    """The compiled kernels of this module, loaded on first use: C (:mod:`ipmap.maps._ckernels`,
    a millisecond) where ipmap's install built them, else numba's (compiled, or loaded from
    numba's cache: 0.3-0.5 s); see :mod:`ipmap._native`. Importing ipmap loads neither."""
    from ipmap.maps import _ckernels as C

    if _native.use_c(C.load, "map kernels"):
        return SimpleNamespace(
            cell_keys=C.cell_keys,
            cell_quantiles=C.cell_quantiles,
            link_labels=C.link_labels,
            plane_fit=C.plane_fit,
            edges=C.edges,
        )
    jit = numba_module().njit(cache=True)
    globals()["_find"] = jit(_find_py)
    return SimpleNamespace(
        cell_keys=_jit_cell_keys(jit(_cell_keys_py)),
        cell_quantiles=jit(_cell_quantiles_py),
        link_labels=jit(_link_labels_py),
        plane_fit=jit(_plane_fit_py),
        edges=jit(_edges_py),
    )


def _jit_cell_keys(kernel):
    """The numba cell_keys with the C one's arguments (a strided view of z is passed as it
    is)."""

    def cell_keys(ij, z, nx, ny, z0, bits, keys):
        got = kernel(ij, z, nx, ny, z0, bits, keys)
        if got < 0:
            raise ValueError("cell_keys: a cell outside the grid or a height outside the bits")
        return got

    return cell_keys


def _cell_low_quantile(
    ij: np.ndarray, z: np.ndarray, shape: tuple[int, int], q: float, span_m: float | None = None
):
    """Per-cell q-quantile of z (NaN for empty cells), with one integer sort; with
    ``span_m``, also the highest z below that quantile + span_m (a riser's top).

    z is quantised to 1 mm and packed below the cell index, so a single ``np.sort`` of int64
    keys orders points by (cell, z); a lexsort of two arrays is several times slower. The
    keys are made, and the sorted runs read, by one compiled pass each: the numpy passes
    they replace made a dozen arrays the size of the cloud (0.02 s and 5500 page faults for
    0.58 M points).
    """
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q: a quantile between 0 and 1, not {q}")
    k = _kernels()
    z0, z_max = float(z.min()), float(z.max())
    bits = max(1, int(np.rint((z_max - z0) * 1000.0)).bit_length())
    if bits + max(1, shape[0] * shape[1]).bit_length() > 62:
        raise DataError(
            f"the cloud's heights span {z_max - z0:.3g} m over {shape[0]} x {shape[1]} cells: "
            "more than a terrain grid can sort in millimetres (is a coordinate corrupt?)"
        )
    keys = np.empty(len(z), np.int64)
    z = np.asarray(z, np.float64)
    ij = np.ascontiguousarray(ij, np.int64)
    ordered = k.cell_keys(ij, z, shape[0], shape[1], z0, bits, keys)
    # A fused cloud comes out in voxel order, so its keys are nearly sorted already: then
    # numpy's stable sort (timsort, which merges existing runs) is ~15x faster than quicksort;
    # on an unordered cloud quicksort is the faster one.
    keys.sort(kind="stable" if len(keys) > 1 and ordered > 0.9 * len(keys) else "quicksort")
    out = np.full(shape[0] * shape[1], np.nan)
    top = None if span_m is None else np.full(shape[0] * shape[1], np.nan)
    span = 0 if span_m is None else int(round(span_m * 1000.0))
    k.cell_quantiles(keys, bits, float(q), z0, span, out, top)
    if top is None:
        return out.reshape(shape)
    return out.reshape(shape), top.reshape(shape)


def _nearest_fill(values: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values of the nearest ``mask`` cell everywhere, distance to it in cells)."""

    dist, near = distance_and_nearest(mask)
    return values.ravel()[near].reshape(values.shape), dist


def _find_py(parent, k):
    root = k
    while parent[root] != root:
        root = parent[root]
    while parent[k] != root:
        nxt = parent[k]
        parent[k] = root
        k = nxt
    return root


_find = _find_py  # the compiled version once _kernels() ran


def _link_labels_py(filled, linkable, max_step):
    """Connected pieces of ``linkable`` cells, 4-neighbours joined where their heights
    differ by at most max_step (union-find); each other cell is a piece of its own. Returns
    the root cell index of every cell."""
    nx, ny = filled.shape
    parent = np.arange(nx * ny)
    for i in range(nx):
        for j in range(ny):
            if not linkable[i, j]:
                continue
            k = i * ny + j
            if (
                i + 1 < nx
                and linkable[i + 1, j]
                and abs(filled[i + 1, j] - filled[i, j]) <= max_step
            ):
                a, b = _find(parent, k), _find(parent, k + ny)
                if a != b:
                    parent[max(a, b)] = min(a, b)
            if (
                j + 1 < ny
                and linkable[i, j + 1]
                and abs(filled[i, j + 1] - filled[i, j]) <= max_step
            ):
                a, b = _find(parent, k), _find(parent, k + 1)
                if a != b:
                    parent[max(a, b)] = min(a, b)
    for k in range(nx * ny):
        parent[k] = _find(parent, k)
    return parent.reshape(nx, ny)


def _support_surface(
    low: np.ndarray,
    flat: np.ndarray,
    seeds: np.ndarray,
    cfg: TerrainConfig,
    res: float,
    filled: np.ndarray,
    dist: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(support cells, support elevation everywhere): the support surface (see the module
    docstring, step 2) among ``flat``, observed cells without a wall in them; ``filled``,
    ``dist``: the nearest flat cell's elevation and distance (cells)."""
    linkable = dist <= cfg.gap_bridge_m / res
    label = _kernels().link_labels(filled, linkable, cfg.max_step_m)
    lab_obs = label[flat]
    counts = np.bincount(lab_obs, minlength=label.size)
    chosen = np.zeros(len(counts), bool)
    chosen[np.argmax(counts)] = True
    chosen[label[seeds]] = True
    support = flat & chosen[label]
    # Pieces cut off from the trajectory's ground but at its height are ground too.
    gs, _ = _nearest_fill(low, support)
    level = np.abs(low - gs) <= 0.5 * cfg.max_step_m
    at_level = np.bincount(lab_obs, weights=level[flat], minlength=len(counts))
    chosen |= (at_level >= 0.5 * np.maximum(counts, 1)) & (counts > 0)
    support = flat & chosen[label]
    # the support elevation everywhere: its own where it is support, else the nearest
    # support cell's (those added last are at that height anyway)
    return support, np.where(support, low, gs)


def _plane_fit_py(ground, support, halves):
    """Plane-fit gradients for several window half-widths from one set of prefix sums."""
    nx, ny = ground.shape
    # prefix sums of the plane-fit moments: w, wx, wy, wxx, wyy, wxy, wz, wxz, wyz
    P = np.zeros((nx + 1, ny + 1, 9))
    z0 = 0.0
    n0 = 0
    for i in range(nx):
        for j in range(ny):
            if support[i, j]:
                z0 += ground[i, j]
                n0 += 1
    z0 = z0 / max(n0, 1)
    for i in range(nx):
        x = float(i)
        for j in range(ny):
            if support[i, j]:
                y = float(j)
                z = ground[i, j] - z0
                P[i + 1, j + 1, 0] = 1.0
                P[i + 1, j + 1, 1] = x
                P[i + 1, j + 1, 2] = y
                P[i + 1, j + 1, 3] = x * x
                P[i + 1, j + 1, 4] = y * y
                P[i + 1, j + 1, 5] = x * y
                P[i + 1, j + 1, 6] = z
                P[i + 1, j + 1, 7] = x * z
                P[i + 1, j + 1, 8] = y * z
    for i in range(nx + 1):
        for j in range(1, ny + 1):
            for m in range(9):
                P[i, j, m] += P[i, j - 1, m]
    for j in range(ny + 1):
        for i in range(1, nx + 1):
            for m in range(9):
                P[i, j, m] += P[i - 1, j, m]
    nh = len(halves)
    gx = np.full((nh, nx, ny), np.nan)
    gy = np.full((nh, nx, ny), np.nan)
    for h in range(nh):
        half = halves[h]
        w = 2 * half + 1
        area = float(w * w)
        for i in range(nx):
            i0 = max(i - half, 0)
            i1 = min(i + half + 1, nx)
            S = np.empty(9)
            for j in range(ny):
                j0 = max(j - half, 0)
                j1 = min(j + half + 1, ny)
                for m in range(9):
                    S[m] = (P[i1, j1, m] - P[i0, j1, m] - P[i1, j0, m] + P[i0, j0, m]) / area
                s0 = S[0]
                if s0 < 0.25:
                    continue
                cxx = S[3] - S[1] * S[1] / s0
                cyy = S[4] - S[2] * S[2] / s0
                cxy = S[5] - S[1] * S[2] / s0
                cxz = S[7] - S[1] * S[6] / s0
                cyz = S[8] - S[2] * S[6] / s0
                det = cxx * cyy - cxy * cxy
                # a plane needs a spread of cells: a quarter of the window, not in a line
                if not det > 1e-3 * s0 * s0 * w**4:
                    continue
                gx[h, i, j] = (cyy * cxz - cxy * cyz) / det
                gy[h, i, j] = (cxx * cyz - cxy * cxz) / det
    return gx, gy


def _plane_fit(
    ground: np.ndarray,
    support: np.ndarray,
    widths: tuple[int, ...],
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per window width w: (gx, gy), the gradient (m per cell) of the least-squares plane
    over the w x w window of support cells around each cell (window sums from prefix sums);
    NaN where the window has too few cells (under a quarter) or they lie on a line."""
    gx, gy = _kernels().plane_fit(
        np.ascontiguousarray(ground, dtype=np.float64),
        np.ascontiguousarray(support, dtype=np.bool_),
        np.array([w // 2 for w in widths], dtype=np.int64),
    )
    return [(gx[k], gy[k]) for k in range(len(widths))]


def _footprint_geometry(
    ground: np.ndarray, support: np.ndarray, cfg: TerrainConfig, res: float
) -> tuple[np.ndarray, np.ndarray, tuple]:
    """(slope rad, step m) per cell over the square footprint, from support cells only, and
    the gradient of a 5 x 5 plane fit (the local slope)."""
    w = 2 * max(1, int(round(cfg.footprint_radius_m / res))) + 1
    (gx, gy), local = _plane_fit(ground, support, (w, 5))
    slope = np.arctan(np.hypot(gx, gy) / res)
    hi = ndimage.maximum_filter(np.where(support, ground, -np.inf), size=w, mode="nearest")
    lo = ndimage.minimum_filter(np.where(support, ground, np.inf), size=w, mode="nearest")
    step = np.where(np.isfinite(hi) & np.isfinite(lo), hi - lo, 0.0)
    return slope.astype(np.float32), step.astype(np.float32), local


def _edges_py(low, top, observed, support, limit, gx, gy, robot_h, reach, edge, off):
    nx, ny = low.shape
    for axis in range(2):
        n_lines = ny if axis == 0 else nx
        n = nx if axis == 0 else ny
        for line in range(n_lines):
            for sgn in (1, -1):
                nxt = -1  # the nearest observed cell beyond the current one, towards sgn
                start = n - 1 if sgn > 0 else 0
                stop = -1 if sgn > 0 else n
                for q in range(start, stop, -sgn):
                    i = q if axis == 0 else line
                    j = line if axis == 0 else q
                    if not observed[i, j]:
                        continue
                    if nxt >= 0 and abs(nxt - q) <= reach:
                        bi = nxt if axis == 0 else line
                        bj = line if axis == 0 else nxt
                        dist = abs(nxt - q)
                        g = gx[i, j] if axis == 0 else gy[i, j]
                        if g != g:
                            g = 0.0
                        descent = max(0.0, -sgn * g) * (dist - 1)
                        jump = low[i, j] - low[bi, bj] - descent
                        if jump > limit[i, j] and (support[i, j] or jump < robot_h):
                            edge[i, j] = True
                            off[i, j, axis] += 0.5 * sgn
                        elif dist == 1:
                            rise = top[i, j] - low[bi, bj]
                            if rise > limit[i, j] and rise < robot_h:
                                edge[i, j] = True
                    nxt = q


def _edges(
    low: np.ndarray,
    top: np.ndarray,
    observed: np.ndarray,
    support: np.ndarray,
    step: np.ndarray,
    grad: tuple[np.ndarray, np.ndarray],
    cfg: TerrainConfig,
    res: float,
) -> tuple[np.ndarray, np.ndarray]:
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
    # one cell wider than the footprint, so that the flight's first riser is in it
    flight = ndimage.maximum_filter(step, size=3) > cfg.max_step_m
    limit = np.where(flight, 0.5 * cfg.max_step_m, cfg.max_step_m)
    _kernels().edges(
        np.nan_to_num(low),
        np.nan_to_num(top),
        observed,
        support,
        limit,
        grad[0],
        grad[1],
        cfg.robot_height_m,
        reach,
        edge,
        off,
    )
    np.clip(off, -0.5, 0.5, out=off)
    return edge, off


def analyse(
    points: np.ndarray,
    grid: Grid2D,
    cfg: TerrainConfig,
    cells: np.ndarray | None = None,
    trajectory_xy: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The elevation map of a cloud: support elevation, support surface, slope, step,
    traversability and obstacle edges (grids), see the module docstring."""
    res = grid.resolution_m
    ij = grid.cell_of(points[:, :2]) if cells is None else cells
    ok = grid.inside(ij)
    if not ok.any():
        raise DataError("no points inside the map grid: cannot estimate the ground")
    # (a map's own grid holds every point: no copies of the cloud then)
    ij_in, z_in = (ij, points[:, 2]) if ok.all() else (ij[ok], points[ok, 2])
    low, top = _cell_low_quantile(ij_in, z_in, grid.shape, cfg.ground_quantile, cfg.robot_height_m)
    observed = np.isfinite(low)
    # A cell holding a face higher than a step (a wall, a box's side) is not ground: its low
    # quantile would sit part-way up the face.
    flat = observed & (top - low <= cfg.max_step_m)
    if not flat.any():
        raise DataError("no ground found: every observed cell holds a wall")

    dist, near = distance_and_nearest(flat)
    filled = low.ravel()[near].reshape(low.shape)
    seeds = np.zeros(grid.shape, bool)
    on_path = np.zeros(grid.shape, bool)
    if trajectory_xy is not None and len(trajectory_xy):
        tij = grid.cell_of(np.asarray(trajectory_xy)[:, :2])
        tij = tij[grid.inside(tij)]
        on_path[tij[:, 0], tij[:, 1]] = True
        # the floor right under a forward-looking camera is rarely seen: seed from the
        # nearest observed ground within a metre
        lin = near[tij[:, 0], tij[:, 1]]
        lin = lin[dist[tij[:, 0], tij[:, 1]] <= 1.0 / res]
        seeds.ravel()[lin] = True
    support, ground = _support_surface(low, flat, seeds, cfg, res, filled, dist)
    slope, step, grad = _footprint_geometry(ground, support, cfg, res)
    trav = support & ~(slope > cfg.max_slope_rad) & (step <= cfg.max_step_m)
    edge, off = _edges(low, top, observed, support, step, grad, cfg, res)
    edge &= ~on_path
    trav |= on_path
    return {
        "low": low,
        "observed": observed,
        "support": support,
        "ground": ground,
        "slope": slope,
        "step": step,
        "traversable": trav,
        "edge": edge,
        "edge_offset": off,
    }


def classify(
    points: np.ndarray,
    grid: Grid2D,
    cfg: TerrainConfig,
    base_heights: np.ndarray | None = None,
    trajectory_xy: np.ndarray | None = None,
) -> TerrainResult:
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
        obstacle, ground = absolute_classes(z, cfg, base_heights)
        return absolute_result(obstacle, ground, z, cells, grid, em)
    else:
        ground_height = em["ground"]
        ix = np.clip(cells[:, 0], 0, grid.shape[0] - 1)
        iy = np.clip(cells[:, 1], 0, grid.shape[1] - 1)
        hag = z - ground_height[ix, iy]
        obstacle = (hag > cfg.obstacle_height_m) & (hag < cfg.robot_height_m)
        ground = np.abs(hag) <= cfg.obstacle_height_m
        edge = em["edge"]
    return _result(obstacle, ground, ground_height, hag, cells, edge, em)


def absolute_classes(
    z: np.ndarray, cfg: TerrainConfig, base_heights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """iPlanner's rule: (obstacle, ground) per point from its height alone, which is why
    build_cost_map can analyse the elevation map on a second thread in absolute mode."""
    h = cfg.base_height_m
    if h is None:
        h = (
            float(np.mean(base_heights))
            if base_heights is not None and len(base_heights)
            else cfg.robot_height_m / 1.5
        )
    band = cfg.ground_band_m
    return (z > band) & (z < 1.5 * h), (z > -band) & (z < band)


def absolute_result(obstacle, ground, z, cells, grid: Grid2D, em: dict) -> TerrainResult:
    """The absolute mode's result: ground at 0, heights above it the points' z, no terrain
    edges (iPlanner's rule has none), the elevation map's layers from ``em``."""
    edge = np.zeros(grid.shape, bool)
    return _result(obstacle, ground, np.zeros(grid.shape), z.copy(), cells, edge, em)


def _result(obstacle, ground, ground_height, hag, cells, edge, em: dict) -> TerrainResult:
    return TerrainResult(
        obstacle,
        ground,
        ground_height.astype(np.float32),
        hag,
        cells,
        slope=em["slope"],
        step=em["step"],
        traversable=em["traversable"],
        support=em["support"],
        edge=edge,
        edge_offset=em["edge_offset"],
    )
