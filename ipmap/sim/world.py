"""Worlds for closed-loop evaluation: geometry to ray-cast depth images from, and the exact
free space of a robot on its floor.

A world is loaded from a triangle mesh (``.ply`` / ``.obj``, e.g. a TSDF mesh from
``ipmap fuse --tsdf``), an :mod:`ipmap.sim.synth` scene (``scene.json``, or a folder holding one)
or a JSON list of axis-aligned boxes ``{"boxes": [[xmin, ymin, zmin, xmax, ymax, zmax], ...]}``.
Each loader returns a :class:`World`: an Open3D ``RaycastingScene`` and a 2-D grid of the
floor, marking the cells where geometry reaches into the robot's height band
(``obstacle_height_m`` to ``robot_height_m`` above the floor, the cost maps' traversability
rule, :class:`ipmap.maps.terrain.TerrainConfig`). For scenes and boxes the obstacle footprints are
known analytically and distances to them are exact; for meshes they come from the grid.

The module also plans on that free space: shortest paths (Dijkstra on a 16-connected grid
graph, :func:`scipy.sparse.csgraph.dijkstra`, then shortened by line of sight) and episodes
(start and goal pairs) sampled on it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from ipmap.config import WorldConfig
from ipmap.errors import ConfigError, DataError, FormatError, InputError
from ipmap.maps.cost_models import CostConfig, esdf_cost
from ipmap.maps.costmap import FREE, OBSTACLE, UNKNOWN, CostMap, Grid2D
from ipmap.sim.synth import SceneSpec, build_raycasting_scene

MESH_SUFFIXES = (".ply", ".obj")


@dataclass
class World:
    kind: str
    """``mesh``, ``scene`` or ``boxes``."""
    source: str
    scene: Any
    """An ``open3d.t.geometry.RaycastingScene`` of all the geometry (depth rendering)."""
    grid: Grid2D
    blocked: np.ndarray
    """(nx, ny) bool: geometry inside the robot's height band over the cell."""
    ground: np.ndarray
    """(nx, ny) bool: the cell lies on the floor (outside it the robot leaves the world)."""
    floor_z_m: float
    cfg: WorldConfig
    footprint: Callable[[np.ndarray], np.ndarray] | None = None
    """Exact signed horizontal distance from points (..., 2) to the obstacle footprints
    (negative inside); None for meshes, whose distances come from the grid."""
    ground_fn: Callable[[np.ndarray], np.ndarray] | None = None
    """Floor height at points (..., 2) where it is not flat (synthetic ramps)."""
    info: dict = field(default_factory=dict)
    _fields: dict = field(default_factory=dict, repr=False)

    # grid fields ---------------------------------------------------------------------
    def centres(self) -> np.ndarray:
        """(nx, ny, 2) world xy of every cell centre."""
        nx, ny = self.grid.shape
        ij = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1)
        return self.grid.cell_to_world(ij)

    def obstacle_field(self) -> np.ndarray:
        """(nx, ny) signed horizontal distance from each cell centre to the nearest obstacle
        footprint, metres (exact for scenes and boxes)."""
        if "obstacle" not in self._fields:
            if self.footprint is not None:
                self._fields["obstacle"] = self.footprint(self.centres())
            else:
                self._fields["obstacle"] = signed_distance(self.blocked, self.grid.resolution_m)
        return self._fields["obstacle"]

    def clearance_field(self) -> np.ndarray:
        """(nx, ny) distance from each cell centre to the nearest obstacle or floor edge
        (negative inside either): where the robot's centre may go, inflated by its radius."""
        if "clearance" not in self._fields:
            edge = signed_distance(~self.ground, self.grid.resolution_m)
            self._fields["clearance"] = np.minimum(self.obstacle_field(), edge)
        return self._fields["clearance"]

    def _lookup(self, arr: np.ndarray, xy: np.ndarray, outside) -> np.ndarray:
        ij = self.grid.cell_of(np.asarray(xy, np.float64))
        nx, ny = self.grid.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)
        out = np.full(ij.shape[:-1], outside, dtype=arr.dtype)
        out[inside] = arr[ij[inside][:, 0], ij[inside][:, 1]]
        return out

    # queries -------------------------------------------------------------------------
    def obstacle_distance(self, xy: np.ndarray) -> np.ndarray:
        """Signed horizontal distance from points (..., 2) to the nearest obstacle: a robot
        of radius r centred there collides when it is below r."""
        if self.footprint is not None:
            return self.footprint(np.asarray(xy, np.float64))
        return self._lookup(self.obstacle_field(), xy, np.inf)

    def on_ground(self, xy: np.ndarray) -> np.ndarray:
        """Whether points (..., 2) lie on the floor."""
        return self._lookup(self.ground, xy, False)

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """The clearance field at points (..., 2), bilinear between cell centres."""
        c = self.grid.world_to_cell(np.asarray(xy, np.float64))
        f = self.clearance_field()
        return ndimage.map_coordinates(
            f, c.reshape(-1, 2).T, order=1, mode="constant", cval=-np.inf
        ).reshape(c.shape[:-1])

    def ground_z(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64)
        if self.ground_fn is not None:
            return self.ground_fn(xy)
        return np.full(xy.shape[:-1], self.floor_z_m)

    def cost_map(self, robot_radius_m: float) -> CostMap:
        """The world as a cost map (occupancy, signed distance, the esdf cost model at this
        robot radius, floor height), for drawing and for planners that see the true map."""

        occ = np.where(self.blocked, OBSTACLE, np.where(self.ground, FREE, UNKNOWN))
        esdf = self.obstacle_field()
        cfg = CostConfig(resolution_m=self.grid.resolution_m, robot_radius_m=robot_radius_m)
        cost = esdf_cost(esdf, ~self.ground, cfg)
        return CostMap(
            self.grid,
            {
                "occupancy": occ.astype(np.int8),
                "esdf": esdf.astype(np.float32),
                "cost": cost,
                "ground_height": self.ground_z(self.centres()).astype(np.float32),
            },
        )

    def describe(self) -> dict:
        res = self.grid.resolution_m
        return {
            "kind": self.kind,
            "source": self.source,
            "floor_z_m": round(self.floor_z_m, 4),
            "resolution_m": res,
            "grid_shape": list(self.grid.shape),
            "origin_xy": [round(float(v), 4) for v in self.grid.origin_xy],
            "floor_area_m2": round(float(self.ground.sum()) * res * res, 2),
            "free_area_m2": round(float((self.ground & ~self.blocked).sum()) * res * res, 2),
            **self.info,
        }


def signed_distance(mask: np.ndarray, res: float) -> np.ndarray:
    """Signed distance (metres) from cell centres to the boundary of ``mask`` (True cells),
    negative inside; the boundary is taken half a cell from the centres on either side."""
    if not mask.any():
        return np.full(mask.shape, np.inf)
    if mask.all():
        return np.full(mask.shape, -np.inf)
    out = ndimage.distance_transform_edt(~mask) * res - res / 2
    inside = ndimage.distance_transform_edt(mask) * res - res / 2
    return np.where(mask, -inside, out)


def _grid_over(lo: np.ndarray, hi: np.ndarray, res: float) -> Grid2D:
    n = np.maximum(np.ceil((hi - lo) / res).astype(int), 1)
    if np.prod(n) > 40_000_000:
        raise ConfigError(
            f"the world's grid would have {n[0]}x{n[1]} cells at {res} m: give "
            "a coarser --resolution"
        )
    return Grid2D(np.asarray(lo, np.float64) + res / 2, float(res), (int(n[0]), int(n[1])))


def _o3d():
    from ipmap._o3d import o3d

    return o3d()


# boxes -------------------------------------------------------------------------------
def box_footprint(boxes: np.ndarray, xy: np.ndarray, chunk: int = 250_000) -> np.ndarray:
    """Signed 2-D distance from points (..., 2) to the union of the boxes' (M, 6) footprints
    (exact outside; inside, the depth into the box the point is deepest in)."""
    xy = np.asarray(xy, np.float64)
    flat = xy.reshape(-1, 2)
    out = np.full(len(flat), np.inf)
    lo, hi = boxes[:, None, 0:2], boxes[:, None, 3:5]
    for s in range(0, len(flat), chunk):
        p = flat[s : s + chunk][None]
        q = np.abs(p - (lo + hi) / 2) - (hi - lo) / 2
        sd = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
        if len(boxes):
            out[s : s + chunk] = sd.min(axis=0)
    return out.reshape(xy.shape[:-1])


def _box_meshes(boxes: np.ndarray) -> list:
    o3d = _o3d()
    meshes = []
    for b in boxes:
        m = o3d.geometry.TriangleMesh.create_box(*(b[3:] - b[:3]))
        m.translate(b[:3])
        meshes.append(m)
    return meshes


def _scene_of(meshes: list):
    o3d = _o3d()
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return scene


def _ground_quad(lo: np.ndarray, hi: np.ndarray, z: float):
    o3d = _o3d()
    v = np.array([[lo[0], lo[1], z], [hi[0], lo[1], z], [lo[0], hi[1], z], [hi[0], hi[1], z]])
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(np.array([[0, 1, 2], [2, 1, 3]]))
    )


def parse_boxes(data: object, where: str) -> tuple[np.ndarray, float | None]:
    """(M, 6) boxes and the optional ``floor_z`` of a box-list document."""
    if not isinstance(data, dict) or not isinstance(data.get("boxes"), list):
        raise FormatError(
            f'{where}: expected {{"boxes": [[xmin, ymin, zmin, xmax, ymax, zmax], ...]}}'
        )
    rows = []
    for k, b in enumerate(data["boxes"]):
        ok = (
            isinstance(b, list)
            and len(b) == 6
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in b)
        )
        if ok:
            b = np.asarray(b, np.float64)
            ok = bool(np.isfinite(b).all() and (b[3:] > b[:3]).all())
        if not ok:
            raise FormatError(
                f"{where}: boxes[{k}]: expected 6 finite numbers [xmin, ymin, "
                "zmin, xmax, ymax, zmax] with each min < max"
            )
        rows.append(b)
    if not rows:
        raise FormatError(f"{where}: the box list is empty")
    floor = data.get("floor_z")
    if floor is not None and not (isinstance(floor, (int, float)) and math.isfinite(floor)):
        raise FormatError(f"{where}: floor_z must be a number")
    return np.array(rows), None if floor is None else float(floor)


def load_boxes(path: Path, cfg: WorldConfig, data: object | None = None) -> World:
    """A world of axis-aligned boxes. The floor is ``cfg.floor_z_m``, else the document's
    ``floor_z``, else the top of the lowest box when it is a floor slab (its footprint holds
    every other box), else the lowest box bottom (boxes standing on an implicit floor, which
    is then added as a plane under them)."""
    if data is None:
        data = _read_json(path)
    boxes, doc_floor = parse_boxes(data, str(path))
    slab = int(np.argmin(boxes[:, 5]))
    others = np.delete(boxes, slab, axis=0)
    is_slab = bool(
        len(others)
        and (boxes[slab, :2] <= others[:, :2].min(0)).all()
        and (boxes[slab, 3:5] >= others[:, 3:5].max(0)).all()
    )
    floor = cfg.floor_z_m if cfg.floor_z_m is not None else doc_floor
    if floor is None:
        floor = float(boxes[slab, 5]) if is_slab else float(boxes[:, 2].min())
    if is_slab and abs(boxes[slab, 5] - floor) < 1e-6:
        extent_lo, extent_hi = boxes[slab, :2], boxes[slab, 3:5]
        meshes = _box_meshes(boxes)
    else:
        is_slab = False
        extent_lo, extent_hi = boxes[:, :2].min(0), boxes[:, 3:5].max(0)
        meshes = _box_meshes(boxes) + [_ground_quad(extent_lo - 2.0, extent_hi + 2.0, floor)]
    band = (boxes[:, 5] > floor + cfg.obstacle_height_m) & (
        boxes[:, 2] < floor + cfg.robot_height_m
    )
    solid = boxes[band]
    grid = _grid_over(extent_lo - cfg.margin_m, extent_hi + cfg.margin_m, cfg.resolution_m)

    def footprint(xy: np.ndarray) -> np.ndarray:
        return box_footprint(solid, xy)

    world = World(
        "boxes",
        str(path),
        _scene_of(meshes),
        grid,
        np.zeros(grid.shape, bool),
        np.zeros(grid.shape, bool),
        floor,
        cfg,
        footprint=footprint,
        info={"boxes": len(boxes), "obstacle_boxes": len(solid), "floor_slab": is_slab},
    )
    c = world.centres()
    world._fields["obstacle"] = footprint(c)
    world.blocked = world._fields["obstacle"] < 0
    world.ground = np.all((c >= extent_lo) & (c <= extent_hi), axis=-1)
    return world


# synthetic scenes ----------------------------------------------------------------------
def load_scene(path: Path, cfg: WorldConfig, data: Any = None) -> World:
    """An :mod:`ipmap.sim.synth` scene: the garage's primitives, its ground (flat or a ramp)."""

    if data is None:
        data = _read_json(path)
    try:
        spec = SceneSpec.from_json(data.get("spec", data))
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise FormatError(f"{path}: not an ipmap.sim.synth scene ({exc})") from None
    if cfg.floor_z_m is not None:
        raise ConfigError(f"{path}: a scene has its own ground; leave out the floor height")
    E = spec.half_extent_m
    lo, hi = np.array([-E, -E]), np.array([E, E])
    grid = _grid_over(lo - cfg.margin_m, hi + cfg.margin_m, cfg.resolution_m)
    z_lo, z_hi = cfg.obstacle_height_m, cfg.robot_height_m

    def footprint(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64)
        return spec.footprint_distance(xy.reshape(-1, 2), z_lo, z_hi).reshape(xy.shape[:-1])

    def ground_fn(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64)
        return spec.ground_height(xy[..., 0], xy[..., 1])

    world = World(
        "scene",
        str(path),
        build_raycasting_scene(spec),
        grid,
        np.zeros(grid.shape, bool),
        np.zeros(grid.shape, bool),
        0.0,
        cfg,
        footprint=footprint,
        ground_fn=None if spec.ramp is None else ground_fn,
        info={
            "scene_seed": spec.seed,
            "boxes": len(spec.boxes),
            "cylinders": len(spec.cylinders),
            "ramp": spec.ramp is not None,
        },
    )
    c = world.centres()
    world._fields["obstacle"] = footprint(c)
    world.blocked = world._fields["obstacle"] < 0
    world.ground = (np.abs(c) < E).all(-1)
    return world


# meshes --------------------------------------------------------------------------------
def estimate_floor(
    scene, mesh, lo: np.ndarray, hi: np.ndarray, max_rays: int = 250_000, bin_m: float = 0.02
) -> float:
    """The dominant low horizontal surface: vertical rays from above list every surface
    they cross; of the upward-facing, near-horizontal ones (either facing, when the mesh's
    normals are not oriented) the lowest height bin holding at least a quarter as many hits
    as the fullest bin."""
    import open3d.core as o3c

    step = max(math.sqrt((hi[0] - lo[0]) * (hi[1] - lo[1]) / max_rays), 0.02)
    xs, ys = np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    top = float(hi[2]) + 1.0
    rays = np.zeros((X.size, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = X.ravel(), Y.ravel(), top, -1.0
    hits = scene.list_intersections(o3c.Tensor(rays))
    t, prim = hits["t_hit"].numpy(), hits["primitive_ids"].numpy()
    if len(t) == 0:
        raise DataError("no vertical ray hits the mesh: it has no floor")
    nz = np.asarray(mesh.triangle_normals)[prim, 2]
    z = top - t
    up = nz > 0.95
    flat = up if up.sum() >= 0.1 * (np.abs(nz) > 0.95).sum() else np.abs(nz) > 0.95
    if not flat.any():
        raise DataError(
            "the mesh has no horizontal surface to take as the floor; give the floor height"
        )
    b = np.floor((z[flat] - z[flat].min()) / bin_m).astype(np.int64)
    counts = np.bincount(b)
    first = int(np.flatnonzero(counts >= 0.25 * counts.max())[0])
    sel = b == first
    return float(np.median(z[flat][sel]))


def load_mesh(path: Path, cfg: WorldConfig) -> World:
    """A triangle mesh. Flat floor (given, or :func:`estimate_floor`); a cell is blocked
    where some surface passes through the robot's height band over it (unsigned distances
    at heights through the band, one cell apart) or where the band lies inside a closed
    (watertight) part of the mesh; it is floor where a surface lies just below the band's
    bottom. Open surfaces bound no inside: the interior of an open shell stays free (a robot
    only gets there through its walls)."""
    import open3d.core as o3c

    o3d = _o3d()
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputError(f"{path}: no triangles read (not a readable .ply / .obj mesh)")
    verts = np.asarray(mesh.vertices)
    if not np.isfinite(verts).all():
        raise FormatError(f"{path}: the mesh has non-finite vertices")
    mesh.compute_triangle_normals()
    scene = _scene_of([mesh])
    lo3, hi3 = verts.min(0), verts.max(0)
    floor = cfg.floor_z_m if cfg.floor_z_m is not None else estimate_floor(scene, mesh, lo3, hi3)
    res = cfg.resolution_m
    grid = _grid_over(lo3[:2] - cfg.margin_m, hi3[:2] + cfg.margin_m, res)
    nx, ny = grid.shape
    a, b = floor + cfg.obstacle_height_m, floor + cfg.robot_height_m
    n_levels = max(2, int(math.ceil((b - a) / res)))
    dz = (b - a) / n_levels
    levels = a + dz * (np.arange(n_levels) + 0.5)
    # A surface point in the band over a cell lies within this of some sample point.
    reach = 0.5 * math.sqrt(2 * res * res + dz * dz)
    ij = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2)
    xy = grid.cell_to_world(ij).astype(np.float32)
    blocked = np.zeros(len(xy), bool)
    chunk = max(1, 2_000_000 // n_levels)

    def band_points(sel: np.ndarray):
        p = np.empty((len(sel), n_levels, 3), np.float32)
        p[..., :2] = xy[sel, None]
        p[..., 2] = levels
        return o3c.Tensor(p.reshape(-1, 3))

    for s in range(0, len(xy), chunk):
        sel = np.arange(s, min(s + chunk, len(xy)))
        d = scene.compute_distance(band_points(sel)).numpy().reshape(-1, n_levels)
        blocked[sel] = (d <= reach).any(1)
    solids = _closed_parts(mesh)
    for part in solids:  # inside a closed part, however far from its surface
        v = np.asarray(part.vertices)
        lo, hi = v.min(0), v.max(0)
        if hi[2] < a or lo[2] > b:
            continue
        sel = np.flatnonzero(((xy >= lo[:2]) & (xy <= hi[:2])).all(1) & ~blocked)
        sub = _scene_of([part])
        for s in range(0, len(sel), chunk):
            occ = sub.compute_occupancy(band_points(sel[s : s + chunk])).numpy()
            blocked[sel[s : s + chunk]] |= (occ.reshape(-1, n_levels) > 0.5).any(1)
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = xy, a, -1.0
    t = scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy()
    ground = t <= cfg.obstacle_height_m + 0.1
    return World(
        "mesh",
        str(path),
        scene,
        grid,
        blocked.reshape(nx, ny),
        ground.reshape(nx, ny),
        float(floor),
        cfg,
        info={
            "triangles": len(mesh.triangles),
            "closed_parts": len(solids),
            "floor_estimated": cfg.floor_z_m is None,
        },
    )


def _closed_parts(mesh, max_parts: int = 500) -> list:
    """The watertight connected parts of a mesh (its solids: inside them parity ray tests
    are sound), of the ``max_parts`` largest parts."""
    clusters, counts, _ = mesh.cluster_connected_triangles()
    clusters, counts = np.asarray(clusters), np.asarray(counts)
    if len(counts) == 1:
        return [mesh] if mesh.is_watertight() else []
    parts = []
    for k in np.argsort(-counts)[:max_parts]:
        if counts[k] < 4:  # a closed surface has at least four triangles
            break
        part = type(mesh)(mesh)
        part.remove_triangles_by_mask(clusters != k)
        part.remove_unreferenced_vertices()
        if part.is_watertight():
            parts.append(part)
    return parts


# dispatch ------------------------------------------------------------------------------
def _read_json(path: Path) -> object:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such world file") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise FormatError(f"{path}: not valid JSON ({exc})") from None


def load_world(path: Path | str, cfg: WorldConfig | None = None) -> World:
    """The world in ``path``: a mesh (.ply/.obj), a synth scene (scene.json or its folder)
    or a JSON box list, by content."""
    cfg = cfg or WorldConfig()
    cfg.validate()
    path = Path(path)
    if path.is_dir():
        if not (path / "scene.json").is_file():
            raise InputError(f"{path}: a folder world must hold an ipmap.sim.synth scene.json")
        path = path / "scene.json"
    if not path.is_file():
        raise InputError(f"{path}: no such world file")
    if path.suffix.lower() in MESH_SUFFIXES:
        return load_mesh(path, cfg)
    if path.suffix.lower() != ".json":
        raise InputError(
            f"{path}: unknown world format (give a .ply/.obj mesh, a synth "
            "scene.json or a JSON box list)"
        )
    data = _read_json(path)
    if isinstance(data, dict) and ("spec" in data or "half_extent_m" in data):
        return load_scene(path, cfg, data)
    return load_boxes(path, cfg, data)


# planning on the free space ------------------------------------------------------------
#: Half of the 16-neighbourhood (the graph is undirected) and, per move, the cells it
#: sweeps besides its ends, which must be free too (no cutting corners).
_MOVES = (
    ((1, 0), ()),
    ((0, 1), ()),
    ((1, 1), ((1, 0), (0, 1))),
    ((1, -1), ((1, 0), (0, -1))),
    ((1, 2), ((0, 1), (1, 1))),
    ((2, 1), ((1, 0), (1, 1))),
    ((1, -2), ((0, -1), (1, -1))),
    ((2, -1), ((1, 0), (1, -1))),
)


class FreeSpace:
    """The cells a robot of ``radius_m`` may centre on (clearance >= radius + margin), as a
    grid graph for shortest paths, with connected components for sampling."""

    def __init__(self, world: World, radius_m: float, margin_m: float = 0.05):
        from scipy.sparse import coo_matrix

        self.world, self.radius_m, self.margin_m = world, radius_m, margin_m
        self.free = world.clearance_field() >= radius_m + margin_m
        nx, ny = self.free.shape
        self.node = np.full(self.free.shape, -1, np.int64)
        self.cells = np.argwhere(self.free)
        self.node[self.free] = np.arange(len(self.cells))
        res = world.grid.resolution_m
        rows, cols, w = [], [], []
        for (dx, dy), via in _MOVES:
            i, j = self.cells[:, 0], self.cells[:, 1]
            ok = np.ones(len(i), bool)
            for ox, oy in ((dx, dy), *via):
                ii, jj = i + ox, j + oy
                inside = (ii >= 0) & (ii < nx) & (jj >= 0) & (jj < ny)
                ok &= inside
                ok[inside] &= self.free[ii[inside], jj[inside]]
            rows.append(self.node[i[ok], j[ok]])
            cols.append(self.node[i[ok] + dx, j[ok] + dy])
            w.append(np.full(int(ok.sum()), res * math.hypot(dx, dy)))
        n = len(self.cells)
        self.graph = coo_matrix(
            (np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
        ).tocsr()
        # Every move above also exists as 4-connected steps, so these are the graph's
        # components.
        self.labels, _ = ndimage.label(self.free)
        self._nearest: np.ndarray | None = None

    def snap(self, xy: np.ndarray) -> np.ndarray:
        """The free cell nearest to each point (..., 2), (..., 2) int."""
        if self._nearest is None:
            self._nearest = ndimage.distance_transform_edt(
                ~self.free, return_distances=False, return_indices=True
            )
        g = self.world.grid
        ij = np.clip(g.cell_of(xy), 0, np.array(g.shape) - 1)
        return np.stack(
            [self._nearest[0][ij[..., 0], ij[..., 1]], self._nearest[1][ij[..., 0], ij[..., 1]]], -1
        )

    def tree(self, goal_cell: np.ndarray) -> ShortestPaths:
        from scipy.sparse.csgraph import dijkstra

        g = int(self.node[goal_cell[0], goal_cell[1]])
        if g < 0:
            raise DataError(f"goal cell {tuple(goal_cell)} is not free")
        dist, pred = dijkstra(self.graph, directed=False, indices=g, return_predecessors=True)
        return ShortestPaths(self, g, dist, pred)

    def segment_clear(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether the segments a -> b ((K, 2) each) keep the robot's clearance (sampled
        every quarter cell on the clearance field)."""
        step = self.world.grid.resolution_m / 4
        n = int(np.ceil(np.linalg.norm(b - a, axis=1).max(initial=0.0) / step)) + 1
        t = np.linspace(0.0, 1.0, n)[None, :, None]
        pts = a[:, None] + t * (b - a)[:, None]
        return np.all(self.world.clearance(pts) >= self.radius_m + self.margin_m / 2, axis=1)

    def shorten(self, pts: np.ndarray) -> np.ndarray:
        """A grid path (N, 2) shortened by line of sight: from each kept point, straight to
        the farthest later point it sees."""
        out, i = [pts[0]], 0
        while i < len(pts) - 1:
            later = np.arange(i + 1, len(pts))
            ok = self.segment_clear(np.broadcast_to(pts[i], (len(later), 2)), pts[later])
            ok[0] = True
            i = int(later[np.flatnonzero(ok)[-1]])
            out.append(pts[i])
        return np.array(out)


@dataclass
class ShortestPaths:
    """Shortest paths to one goal cell from every free cell."""

    space: FreeSpace
    goal_node: int
    dist: np.ndarray
    pred: np.ndarray

    def reachable(self, cell: np.ndarray) -> bool:
        n = self.space.node[cell[0], cell[1]]
        return bool(n >= 0 and np.isfinite(self.dist[n]))

    def path(self, start_xy: np.ndarray, goal_xy: np.ndarray) -> np.ndarray | None:
        """The shortened world path (N, 2) from ``start_xy`` (snapped to the nearest free
        cell) to ``goal_xy``, or None when no free path exists."""
        cell = self.space.snap(np.asarray(start_xy, np.float64))
        n = int(self.space.node[cell[0], cell[1]])
        if not np.isfinite(self.dist[n]):
            return None
        nodes = [n]
        while nodes[-1] != self.goal_node:  # a chain of predecessors: inherently sequential
            nodes.append(int(self.pred[nodes[-1]]))
        xy = self.space.world.grid.cell_to_world(self.space.cells[nodes])
        pts = (
            np.vstack(
                [
                    np.asarray(start_xy, np.float64)[None],
                    xy[1:-1],
                    np.asarray(goal_xy, np.float64)[None],
                ]
            )
            if len(xy) > 1
            else np.vstack([start_xy, goal_xy])
        )
        return self.space.shorten(pts)


def path_length(pts: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0


def line_blocked(world: World, a: np.ndarray, b: np.ndarray, radius_m: float) -> np.ndarray:
    """Whether a robot of ``radius_m`` driving straight from a to b ((K, 2) each) hits an
    obstacle (exact distances, sampled every 2 cm)."""
    n = int(np.ceil(np.linalg.norm(b - a, axis=1).max(initial=0.0) / 0.02)) + 1
    t = np.linspace(0.0, 1.0, n)[None, :, None]
    pts = a[:, None] + t * (b - a)[:, None]
    return np.any(world.obstacle_distance(pts) < radius_m, axis=1)


@dataclass
class Episode:
    index: int
    start: np.ndarray
    """(2,) world xy."""
    start_yaw: float
    goal: np.ndarray
    shortest: np.ndarray
    """(N, 2) the shortest free path (shortened grid path)."""
    straight_line_blocked: bool
    tree: ShortestPaths | None = field(default=None, repr=False)
    """Shortest paths to the goal from every free cell."""

    @property
    def shortest_length_m(self) -> float:
        return path_length(self.shortest)


def sample_episodes(
    space: FreeSpace,
    n: int,
    seed: int,
    distance_m: tuple[float, float],
    require_obstacle: bool = False,
    max_rounds: int = 200,
) -> list[Episode]:
    """``n`` start/goal pairs on free cells, ``distance_m`` apart (straight-line distance),
    connected by a free path; with ``require_obstacle`` only pairs whose straight line hits
    an obstacle. Deterministic for a seed. The start faces the goal."""
    rng = np.random.default_rng(seed)
    cells = space.cells
    if len(cells) < 2:
        raise DataError(
            f"{space.world.source}: no free floor for a robot of radius {space.radius_m} m"
        )
    world = space.world
    episodes: list[Episode] = []
    for _ in range(max_rounds):
        m = 256
        a = cells[rng.integers(len(cells), size=m)]
        b = cells[rng.integers(len(cells), size=m)]
        pa, pb = world.grid.cell_to_world(a), world.grid.cell_to_world(b)
        d = np.linalg.norm(pb - pa, axis=1)
        ok = (
            (d >= distance_m[0])
            & (d <= distance_m[1])
            & (space.labels[a[:, 0], a[:, 1]] == space.labels[b[:, 0], b[:, 1]])
        )
        if not ok.any():
            continue
        blocked = np.zeros(m, bool)
        blocked[ok] = line_blocked(world, pa[ok], pb[ok], space.radius_m)
        if require_obstacle:
            ok &= blocked
        for k in np.flatnonzero(ok):
            tree = space.tree(b[k])
            path = tree.path(pa[k], pb[k])
            if path is None:
                continue
            yaw = math.atan2(pb[k, 1] - pa[k, 1], pb[k, 0] - pa[k, 0])
            episodes.append(Episode(len(episodes), pa[k], yaw, pb[k], path, bool(blocked[k]), tree))
            if len(episodes) == n:
                return episodes
    raise DataError(
        f"{world.source}: only {len(episodes)} of {n} episodes could be placed "
        f"({distance_m[0]:g}-{distance_m[1]:g} m apart"
        f"{', straight line blocked' if require_obstacle else ''})"
    )


def tour(
    space: FreeSpace,
    length_m: float,
    seed: int,
    leg_m: tuple[float, float] = (3.0, 12.0),
    max_tries: int = 10_000,
) -> np.ndarray:
    """A polyline (N, 2) of at least ``length_m`` through the free space: shortest paths
    (shortened by line of sight) between random waypoints ``leg_m`` apart, one after the
    other. It passes around obstacles as close as the free space lets it, with goals ahead
    behind them, which a loop kept clear of obstacles never shows: training data driven
    along it looks like the closed-loop episodes of :func:`sample_episodes`. Deterministic
    for a seed."""
    rng = np.random.default_rng(seed)
    cells = space.cells
    if len(cells) < 2:
        raise DataError(
            f"{space.world.source}: no free floor for a robot of radius {space.radius_m} m"
        )
    grid = space.world.grid
    # Start in the largest free component, so that the tour can go anywhere from there.
    sizes = np.bincount(space.labels[cells[:, 0], cells[:, 1]])
    sizes[0] = 0
    mine = cells[space.labels[cells[:, 0], cells[:, 1]] == int(np.argmax(sizes))]
    here = mine[rng.integers(len(mine))]
    pts, total = [grid.cell_to_world(here)[None]], 0.0
    for _ in range(max_tries):
        if total >= length_m:
            break
        there = mine[rng.integers(len(mine))]
        d = float(np.linalg.norm(there - here)) * grid.resolution_m
        if not leg_m[0] <= d <= leg_m[1]:
            continue
        leg = space.tree(there).path(grid.cell_to_world(here), grid.cell_to_world(there))
        if leg is None:
            continue
        pts.append(leg[1:])
        total += path_length(leg)
        here = there
    if total < length_m:
        raise DataError(
            f"{space.world.source}: the free space holds no {length_m:g} m tour "
            f"(legs {leg_m[0]:g}-{leg_m[1]:g} m)"
        )
    return np.vstack(pts)


__all__ = [
    "Episode",
    "FreeSpace",
    "ShortestPaths",
    "World",
    "WorldConfig",
    "box_footprint",
    "estimate_floor",
    "line_blocked",
    "load_boxes",
    "load_mesh",
    "load_scene",
    "load_world",
    "path_length",
    "sample_episodes",
    "signed_distance",
    "tour",
]
