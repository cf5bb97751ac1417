"""CostMap: a 2-D grid of named layers with world <-> cell conversion, sampling, and HDF5 I/O.

Grid convention (iPlanner's): layers are indexed ``[ix, iy]``; cell (ix, iy) is centred on
world point ``origin + (ix, iy) * resolution``; a world point belongs to the cell
``round((p - origin) / resolution)``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ipmap import __version__
from ipmap.atomic import temp_path
from ipmap.errors import ConfigError, InputError

#: Occupancy codes.
UNKNOWN, FREE, OBSTACLE = -1, 0, 1
LAYER_UNITS = {"occupancy": "-1 unknown, 0 free, 1 obstacle", "esdf": "m", "ground_height": "m",
               "cost": "cost", "obstacle_points": "count", "slope": "rad", "step": "m",
               "traversable": "1 traversable, 0 not"}
SCHEMA_VERSION = 1
#: Grids over this many bytes (all layers) are refused rather than allocated.
MAX_GRID_BYTES = 2 * 1024**3


def column_bounds(points: np.ndarray, columns: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-column (min, max) of an (N, D) array; column by column, because numpy's axis-0
    reduction of a tall array is about ten times slower."""
    cols = range(points.shape[1] if columns is None else columns)
    return (np.array([points[:, k].min() for k in cols]),
            np.array([points[:, k].max() for k in cols]))


@dataclass
class Grid2D:
    """Geometry of a 2-D grid."""

    origin_xy: np.ndarray
    """World (x, y) of the centre of cell (0, 0), metres."""
    resolution_m: float
    shape: tuple[int, int]
    """(num_x, num_y)."""

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """Continuous cell coordinates (cell centres at integers)."""
        c = np.asarray(xy, dtype=np.float64)[..., :2] - self.origin_xy
        c /= self.resolution_m
        return c

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """Integer cell index (rounding), may be outside the grid."""
        c = self.world_to_cell(xy)
        return np.rint(c, out=c).astype(np.int64)

    def cell_to_world(self, ij: np.ndarray) -> np.ndarray:
        return self.origin_xy + np.asarray(ij, dtype=np.float64) * self.resolution_m

    def inside(self, ij: np.ndarray) -> np.ndarray:
        return ((ij[..., 0] >= 0) & (ij[..., 0] < self.shape[0])
                & (ij[..., 1] >= 0) & (ij[..., 1] < self.shape[1]))

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (num_x,) and y (num_y,) of the cell centres."""
        return (self.origin_xy[0] + np.arange(self.shape[0]) * self.resolution_m,
                self.origin_xy[1] + np.arange(self.shape[1]) * self.resolution_m)

    @property
    def extent_m(self) -> tuple[float, float]:
        return self.shape[0] * self.resolution_m, self.shape[1] * self.resolution_m


def grid_around(lo_xy: np.ndarray, hi_xy: np.ndarray, resolution_m: float, clear_m: float,
                multiple: int = 1, n_layers: int = 6) -> Grid2D:
    """A grid covering [lo, hi] grown by ``clear_m``, centred on the data, with cell counts
    rounded up to ``multiple`` (iPlanner uses 10). Refuses absurd sizes."""
    if not resolution_m > 0:
        raise ConfigError(f"resolution must be positive, got {resolution_m}")
    lo, hi = np.asarray(lo_xy, float), np.asarray(hi_xy, float)
    extent = (hi - lo) + 2 * clear_m
    num = np.ceil(extent / resolution_m / multiple).astype(np.int64) * multiple
    num = np.maximum(num, multiple)
    nbytes = int(num[0]) * int(num[1]) * 4 * n_layers
    if nbytes > MAX_GRID_BYTES:
        raise ConfigError(
            f"a {extent[0]:.1f} m x {extent[1]:.1f} m map at {resolution_m} m needs "
            f"{num[0]} x {num[1]} cells ({nbytes / 1e9:.1f} GB); use a coarser resolution"
        )
    centre = (lo + hi) / 2
    origin = centre - num / 2 * resolution_m
    return Grid2D(origin, float(resolution_m), (int(num[0]), int(num[1])))


@dataclass
class CostMap:
    """A cost map: grid geometry plus named float32 layers, all of shape ``grid.shape``."""

    grid: Grid2D
    layers: dict[str, np.ndarray] = field(default_factory=dict)
    frame: str = "world"
    """Name of the world frame the map is expressed in."""
    metadata: dict = field(default_factory=dict)
    """Config, source description, ipmap version: everything that made it."""
    esdf3d: np.ndarray | None = None
    """Optional 3-D signed distance (nx, ny, nz), metres."""
    esdf3d_origin: np.ndarray | None = None
    """World (x, y, z) of the centre of voxel (0, 0, 0)."""
    esdf3d_voxel_m: float | None = None
    trajectory_xyz: np.ndarray | None = None
    """(N, 3) camera positions of the source, for display."""

    @property
    def resolution_m(self) -> float:
        return self.grid.resolution_m

    def setting(self, section: str, name: str, default=None):
        """A value of the map config that built this map (``terrain`` or ``cost`` section)."""
        return self.metadata.get("map_config", {}).get(section, {}).get(name, default)

    def layer(self, name: str) -> np.ndarray:
        if name not in self.layers:
            raise ConfigError(f"map has no layer {name!r} (layers: {', '.join(self.layers)})")
        return self.layers[name]

    def sample(self, name: str, xy: np.ndarray, outside: float = np.nan) -> np.ndarray:
        """Bilinear interpolation of a layer at world points (..., 2+); ``outside`` beyond
        the grid."""
        arr = self.layer(name).astype(np.float64)
        c = self.grid.world_to_cell(xy)
        shape = c.shape[:-1]
        c = c.reshape(-1, 2)
        i0 = np.floor(c).astype(np.int64)
        nx, ny = arr.shape
        ok = (c[:, 0] >= 0) & (c[:, 0] <= nx - 1) & (c[:, 1] >= 0) & (c[:, 1] <= ny - 1)
        i0x = np.clip(i0[:, 0], 0, nx - 2) if nx > 1 else np.zeros(len(c), np.int64)
        i0y = np.clip(i0[:, 1], 0, ny - 2) if ny > 1 else np.zeros(len(c), np.int64)
        fx = np.clip(c[:, 0] - i0x, 0, 1)
        fy = np.clip(c[:, 1] - i0y, 0, 1)
        x1 = np.minimum(i0x + 1, nx - 1)
        y1 = np.minimum(i0y + 1, ny - 1)
        v = (arr[i0x, i0y] * (1 - fx) * (1 - fy) + arr[x1, i0y] * fx * (1 - fy)
             + arr[i0x, y1] * (1 - fx) * fy + arr[x1, y1] * fx * fy)
        v[~ok] = outside
        return v.reshape(shape)

    def lookup(self, name: str, xy: np.ndarray, outside: float = np.nan) -> np.ndarray:
        """Value of the cell containing each world point (nearest cell)."""
        arr = self.layer(name)
        ij = self.grid.cell_of(xy)
        ok = self.grid.inside(ij)
        out = np.full(ij.shape[:-1], outside, dtype=np.float64)
        out[ok] = arr[ij[ok][:, 0], ij[ok][:, 1]]
        return out

    # -- HDF5 ----------------------------------------------------------------------------
    def save(self, path: Path | str) -> None:
        """Write every layer with its geometry, units and provenance (atomically)."""
        import h5py

        path = Path(path)
        tmp = temp_path(path)
        with h5py.File(tmp, "w") as f:
            self.write_h5(f)
        os.replace(tmp, path)

    def write_h5(self, f, with_3d: bool = True) -> None:
        """Write the map into an open HDF5 file or group (``with_3d``: the 3-D ESDF too)."""
        f.attrs["format"] = "ipmap.costmap"
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["ipmap_version"] = __version__
        f.attrs["frame"] = self.frame
        f.attrs["origin_xy"] = self.grid.origin_xy
        f.attrs["resolution_m"] = self.grid.resolution_m
        f.attrs["shape"] = np.asarray(self.grid.shape)
        f.attrs["index_order"] = "[ix, iy]; cell (ix, iy) centred at origin + (ix, iy) * res"
        f.attrs["metadata"] = json.dumps(self.metadata, default=str)
        g = f.create_group("layers")
        for name, arr in self.layers.items():
            d = g.create_dataset(name, data=arr, compression="gzip", compression_opts=4,
                                 shuffle=True)
            d.attrs["units"] = LAYER_UNITS.get(name, "")
        if self.esdf3d is not None and with_3d:
            d = f.create_dataset("esdf3d", data=self.esdf3d.astype(np.float32),
                                 compression="gzip", compression_opts=4, shuffle=True,
                                 chunks=True)
            d.attrs["origin_xyz"] = self.esdf3d_origin
            d.attrs["voxel_m"] = self.esdf3d_voxel_m
            d.attrs["units"] = "m"
        if self.trajectory_xyz is not None:
            f.create_dataset("trajectory_xyz", data=self.trajectory_xyz)

    @staticmethod
    def load(path: Path | str) -> CostMap:
        import h5py

        path = Path(path)
        if path.is_dir():
            path = path / "map.h5"
        if not path.is_file():
            raise InputError(f"{path}: map file not found")
        try:
            with h5py.File(path, "r") as f:
                return CostMap.read_h5(f, str(path))
        except OSError as exc:
            raise InputError(f"{path}: unreadable HDF5 ({exc})") from None

    @staticmethod
    def read_h5(f, where: str) -> CostMap:
        """Read a map from an open HDF5 file or group; ``where`` names it in errors."""
        if f.attrs.get("format") != "ipmap.costmap":
            raise InputError(f"{where}: not an ipmap cost map")
        try:
            grid = Grid2D(np.asarray(f.attrs["origin_xy"], float),
                          float(f.attrs["resolution_m"]),
                          tuple(int(v) for v in f.attrs["shape"]))
            layers = {k: f["layers"][k][()] for k in f["layers"]}
            cm = CostMap(grid, layers, frame=str(f.attrs["frame"]),
                         metadata=json.loads(f.attrs["metadata"]))
            if "esdf3d" in f:
                cm.esdf3d = f["esdf3d"][()]
                cm.esdf3d_origin = np.asarray(f["esdf3d"].attrs["origin_xyz"])
                cm.esdf3d_voxel_m = float(f["esdf3d"].attrs["voxel_m"])
            if "trajectory_xyz" in f:
                cm.trajectory_xyz = f["trajectory_xyz"][()]
        except KeyError as exc:
            raise InputError(f"{where}: cost map is missing {exc}") from None
        for name, arr in cm.layers.items():
            if arr.shape != grid.shape:
                raise InputError(f"{where}: layer {name} has shape {arr.shape}, grid {grid.shape}")
        return cm
