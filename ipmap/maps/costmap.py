"""CostMap: a 2-D grid of named layers with world <-> cell conversion, sampling, and HDF5 I/O.

Grid convention (iPlanner's): layers are indexed ``[ix, iy]``; cell (ix, iy) is centred on
world point ``origin + (ix, iy) * resolution``; a world point belongs to the cell
``round((p - origin) / resolution)``.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ipmap import __version__
from ipmap.atomic import replacing
from ipmap.config import MAX_RESOLUTION_M, MIN_RESOLUTION_M
from ipmap.errors import ConfigError, InputError

#: Occupancy codes.
UNKNOWN, FREE, OBSTACLE = -1, 0, 1
LAYER_UNITS = {
    "occupancy": "-1 unknown, 0 free, 1 obstacle",
    "esdf": "m",
    "ground_height": "m",
    "cost": "cost",
    "obstacle_points": "count",
    "slope": "rad",
    "step": "m",
    "traversable": "1 traversable, 0 not",
}
SCHEMA_VERSION = 1
#: Grids over this many bytes (all layers) are refused rather than allocated.
MAX_GRID_BYTES = 2 * 1024**3
#: Coordinates a map may have: beyond 10 000 km they overflow the renderers' pixel arithmetic.
MAX_COORD_M = 1e7


#: Layer chunks of up to this many bytes, in whole rows (a 530 x 530 float32 layer: 2 chunks)
_CHUNK_BYTES = 1 << 20


def _chunk_shape(arr: np.ndarray) -> tuple[int, ...]:
    if arr.ndim != 2 or arr.size == 0:
        return tuple(max(1, n) for n in arr.shape)
    rows = max(1, min(arr.shape[0], _CHUNK_BYTES // max(1, arr.shape[1] * arr.itemsize)))
    return (rows, arr.shape[1])


def _compressed_chunks(layers: dict[str, np.ndarray]) -> dict[str, list[tuple[tuple, Any]]]:
    """Each layer's chunks as HDF5's shuffle and gzip filters store them, compressed on two
    threads with libdeflate, which releases the GIL (h5py's own gzip filter holds it: it
    blocked the preview, drawn beside map.h5, for 0.06 s of a 300-frame build), and is about
    twice as fast as zlib at the same ratio. Any HDF5 reader inflates them as usual."""
    from concurrent.futures import ThreadPoolExecutor

    import deflate

    def chunk_bytes(arr: np.ndarray, r0: int, rows: int) -> bytes | bytearray:
        block = np.zeros((rows, *arr.shape[1:]), arr.dtype)  # the last chunk is padded
        part = arr[r0 : r0 + rows]
        block[: len(part)] = part
        raw = block.view(np.uint8).reshape(-1, arr.itemsize).T  # the shuffle filter
        return deflate.zlib_compress(np.ascontiguousarray(raw).tobytes(), 4)

    jobs = []
    for name, arr in layers.items():
        arr = np.ascontiguousarray(arr)
        rows = _chunk_shape(arr)[0]
        for r0 in range(0, arr.shape[0] if arr.size else 0, rows):
            jobs.append((name, (r0,) + (0,) * (arr.ndim - 1), arr, r0, rows))
    with ThreadPoolExecutor(2) as pool:
        data = list(pool.map(lambda j: chunk_bytes(j[2], j[3], j[4]), jobs))
    out: dict[str, list[tuple[tuple, Any]]] = {name: [] for name in layers}
    for (name, offset, *_), blob in zip(jobs, data, strict=True):
        out[name].append((offset, blob))
    return out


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
        return (
            (ij[..., 0] >= 0)
            & (ij[..., 0] < self.shape[0])
            & (ij[..., 1] >= 0)
            & (ij[..., 1] < self.shape[1])
        )

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (num_x,) and y (num_y,) of the cell centres."""
        return (
            self.origin_xy[0] + np.arange(self.shape[0]) * self.resolution_m,
            self.origin_xy[1] + np.arange(self.shape[1]) * self.resolution_m,
        )

    @property
    def extent_m(self) -> tuple[float, float]:
        return self.shape[0] * self.resolution_m, self.shape[1] * self.resolution_m


def grid_around(
    lo_xy: np.ndarray,
    hi_xy: np.ndarray,
    resolution_m: float,
    clear_m: float,
    multiple: int = 1,
    n_layers: int = 6,
) -> Grid2D:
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

    def __repr__(self) -> str:
        # The dataclass default would print every array in full (millions of cells).
        nx, ny = self.grid.shape
        ex, ey = self.grid.extent_m
        ox, oy = (float(v) for v in self.grid.origin_xy)
        parts = [
            f"{nx}x{ny} cells at {self.grid.resolution_m:g} m ({ex:g} m x {ey:g} m)",
            f"origin ({ox:g}, {oy:g})",
            f"frame {self.frame!r}",
            f"layers [{', '.join(self.layers)}]",
        ]
        if self.esdf3d is not None:
            parts.append(f"esdf3d {'x'.join(map(str, self.esdf3d.shape))}")
        if self.trajectory_xyz is not None:
            parts.append(f"trajectory {len(self.trajectory_xyz)} poses")
        version = self.metadata.get("ipmap_version")
        if version:
            parts.append(f"ipmap {version}")
        return f"CostMap({', '.join(parts)})"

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
        v = (
            arr[i0x, i0y] * (1 - fx) * (1 - fy)
            + arr[x1, i0y] * fx * (1 - fy)
            + arr[i0x, y1] * (1 - fx) * fy
            + arr[x1, y1] * fx * fy
        )
        v[~ok] = outside
        return v.reshape(shape)

    def lookup(self, name: str, xy: np.ndarray, outside: float = np.nan) -> np.ndarray:
        """Value of the cell containing each world point (nearest cell)."""
        arr = self.layer(name)
        ij = self.grid.cell_of(xy)
        ok = self.grid.inside(ij)
        # one flat gather (cells outside read cell 0, then are replaced): no copies of ij
        flat = np.where(ok, ij[..., 0] * self.grid.shape[1] + ij[..., 1], 0)
        return np.where(ok, arr.reshape(-1).take(flat), np.float64(outside)).astype(
            np.float64, copy=False
        )

    # -- HDF5 ----------------------------------------------------------------------------
    def save(self, path: Path | str) -> None:
        """Write every layer with its geometry, units and provenance (atomically)."""

        import h5py

        path = Path(path)
        # HDF5 writes into memory and Python writes the bytes: a full disk is then a plain
        # OSError (HDF5 itself cannot close a file it failed to flush, and crashes later).
        buf = io.BytesIO()
        with h5py.File(buf, "w") as f:
            self.write_h5(f)
        try:
            with replacing(path) as tmp, open(tmp, "wb") as out:
                out.write(buf.getbuffer())
        except OSError as exc:  # a full disk: the old map stays, no temporary file
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None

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
        chunks = _compressed_chunks(self.layers)
        for name, arr in self.layers.items():
            d = g.create_dataset(
                name,
                shape=arr.shape,
                dtype=arr.dtype,
                chunks=_chunk_shape(arr),
                compression="gzip",
                compression_opts=4,
                shuffle=True,
            )
            for offset, data in chunks[name]:
                d.id.write_direct_chunk(offset, data)
            d.attrs["units"] = LAYER_UNITS.get(name, "")
        if self.esdf3d is not None and with_3d:
            d = f.create_dataset(
                "esdf3d",
                data=self.esdf3d.astype(np.float32),
                compression="gzip",
                compression_opts=4,
                shuffle=True,
                chunks=True,
            )
            d.attrs["origin_xyz"] = self.esdf3d_origin
            d.attrs["voxel_m"] = self.esdf3d_voxel_m
            d.attrs["units"] = "m"
        if self.trajectory_xyz is not None:
            f.create_dataset("trajectory_xyz", data=self.trajectory_xyz)

    @staticmethod
    def load(path: Path | str) -> CostMap:
        """Read and check a map file (or a map directory's ``map.h5``): the one loader of
        validate, info, render, export-dataset and training. Every field is checked here, and
        anything wrong is an InputError naming the file and the field."""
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
        try:
            return _read_checked(f, where)
        except (KeyError, ValueError, TypeError, OSError) as exc:
            # h5py's answers to objects of the wrong kind; every expected case is named above
            raise InputError(f"{where}: unreadable cost map ({str(exc)[:120]})") from None


#: Layers every map has, and which of them must be finite everywhere.
REQUIRED_LAYERS = ("cost", "esdf", "occupancy", "ground_height")
FINITE_LAYERS = ("cost", "esdf", "occupancy")


#: ipmap's HDF5 files nest at most three groups deep (env.h5 map/layers/cost); a walk for
#: links stops below this, so a hard-link cycle cannot make it run forever.
_MAX_H5_DEPTH = 8


def check_hdf5_links(group, where: str, prefix: str = "", depth: int = 0) -> None:
    """Refuse soft and external links anywhere under an open HDF5 ``group``: an external link
    reads another file (outside the dataset), a soft link another object than the one named.
    ipmap writes neither. Raises InputError naming ``where`` and the field."""
    import h5py

    if depth > _MAX_H5_DEPTH:
        return
    for name in group:
        link = group.get(name, getlink=True)
        member = f"{prefix}{name}"
        if isinstance(link, h5py.ExternalLink | h5py.SoftLink):
            from ipmap.dataset.schema import short_repr  # only on the error path: heavy

            if isinstance(link, h5py.ExternalLink):
                raise InputError(
                    f"{where}: {member} is an HDF5 external link (to "
                    f"{short_repr(link.filename)}:{short_repr(link.path)}); "
                    f"refusing to read outside the file"
                )
            raise InputError(
                f"{where}: {member} is an HDF5 soft link (to "
                f"{short_repr(link.path)}); ipmap writes none, refusing it"
            )
        obj = group.get(name)
        if isinstance(obj, h5py.Group):
            check_hdf5_links(obj, where, f"{member}/", depth + 1)


def _bad(where: str, field: str, what: str, value=None) -> InputError:
    from ipmap.dataset.schema import short_repr

    got = "" if value is None else f", got {short_repr(value)}"
    return InputError(f"{where}: {field} {what}{got}")


def _attr_array(f, name: str, where: str, length: int | None, kind: str = "f") -> np.ndarray:
    """A numeric attribute as a 1-D (``length``) or scalar (None) array of finite numbers."""
    if name not in f.attrs:
        raise _bad(where, name, "missing")
    raw = f.attrs[name]
    a = np.asarray(raw)
    if a.dtype.kind not in ("iuf" if kind == "f" else "iu"):
        raise _bad(where, name, "is not " + ("a number" if kind == "f" else "an integer"), raw)
    if length is None:
        if a.size != 1:
            raise _bad(where, name, "must be one number", raw)
    elif a.shape != (length,):
        raise _bad(where, name, f"must be {length} numbers", raw)
    if not np.isfinite(a.astype(np.float64)).all():
        raise _bad(where, name, "must be finite", raw)
    return a


def _layer(d, where: str, name: str, shape: tuple | None, ndim: int) -> np.ndarray:
    if not hasattr(d, "dtype") or not hasattr(d, "shape"):
        raise _bad(where, name, "is not an array (an HDF5 group?)")
    if len(d.shape) != ndim or (shape is not None and tuple(d.shape) != tuple(shape)):
        want = "x".join(map(str, shape)) if shape is not None else f"{ndim}-D"
        raise _bad(where, name, f"has shape {tuple(d.shape)}, expected {want}")
    if d.dtype.kind not in "iubf":
        raise _bad(where, name, f"has dtype {d.dtype}, not numbers")
    if int(np.prod(d.shape, dtype=np.float64)) * d.dtype.itemsize > MAX_GRID_BYTES:
        raise _bad(where, name, f"{tuple(d.shape)} is larger than any map ipmap writes")
    return d[()]


def _read_checked(f, where: str) -> CostMap:
    fmt = f.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode(errors="replace")
    if fmt != "ipmap.costmap":
        raise InputError(f"{where}: not an ipmap cost map")
    version = f.attrs.get("schema_version")
    if not (
        np.asarray(version).dtype.kind in "iu"
        and np.asarray(version).shape == ()
        and int(version) == SCHEMA_VERSION
    ):
        raise _bad(
            where,
            "schema_version",
            f"must be {SCHEMA_VERSION} (the version this ipmap reads and writes)",
            version,
        )
    check_hdf5_links(f, where)
    origin = _attr_array(f, "origin_xy", where, 2).astype(np.float64)
    if not (np.abs(origin) < MAX_COORD_M).all():
        raise _bad(where, "origin_xy", f"must lie within {MAX_COORD_M:g} m of 0", origin)
    res = float(_attr_array(f, "resolution_m", where, None).reshape(()))
    if not res > 0:
        raise _bad(where, "resolution_m", "must be positive", res)
    if not MIN_RESOLUTION_M < res <= MAX_RESOLUTION_M:
        raise _bad(
            where, "resolution_m", f"must be in ({MIN_RESOLUTION_M:g}, {MAX_RESOLUTION_M:g}] m", res
        )
    shape_a = _attr_array(f, "shape", where, 2, kind="i")
    shape = (int(shape_a[0]), int(shape_a[1]))
    if min(shape) < 1:
        raise _bad(where, "shape", "must be two positive cell counts", shape)
    if not (np.abs(origin) + np.asarray(shape, dtype=np.float64) * res < MAX_COORD_M).all():
        raise _bad(where, "shape", f"times resolution_m reaches beyond {MAX_COORD_M:g} m", shape)
    frame = f.attrs.get("frame", "world")
    if isinstance(frame, bytes):
        frame = frame.decode(errors="replace")
    if not isinstance(frame, str):
        raise _bad(where, "frame", "must be a string", frame)
    raw_meta = f.attrs.get("metadata", "{}")
    if isinstance(raw_meta, bytes):
        raw_meta = raw_meta.decode(errors="replace")
    if not isinstance(raw_meta, str):
        raise _bad(where, "metadata", "must be JSON text", raw_meta)
    try:
        metadata = json.loads(raw_meta)
    except (ValueError, RecursionError):
        raise _bad(where, "metadata", "is not JSON") from None
    if not isinstance(metadata, dict):
        raise _bad(where, "metadata", "must be a JSON object", type(metadata).__name__)
    g = f.get("layers")
    if g is None or not hasattr(g, "keys") or hasattr(g, "dtype"):
        raise _bad(where, "layers", "must be a group of 2-D arrays")
    layers = {k: _layer(g[k], where, f"layers/{k}", shape, 2) for k in g}
    for name in REQUIRED_LAYERS:
        if name not in layers:
            raise _bad(where, f"layers/{name}", "missing")
    for name in FINITE_LAYERS:
        if not np.isfinite(layers[name]).all():
            raise _bad(where, f"layers/{name}", "has non-finite values")
    if layers["cost"].size and layers["cost"].min() < 0:
        raise _bad(where, "layers/cost", "has negative values", float(layers["cost"].min()))
    occ = layers["occupancy"]
    if occ.dtype.kind not in "iu":
        raise _bad(where, "layers/occupancy", f"has dtype {occ.dtype}, not integer codes")
    if not np.isin(occ, (UNKNOWN, FREE, OBSTACLE)).all():
        bad = occ[~np.isin(occ, (UNKNOWN, FREE, OBSTACLE))].flat[0]
        raise _bad(where, "layers/occupancy", "has values other than -1, 0, 1", int(bad))
    cm = CostMap(Grid2D(origin, res, shape), layers, frame=frame, metadata=metadata)
    if "esdf3d" in f:
        cm.esdf3d = _layer(f["esdf3d"], where, "esdf3d", None, 3)
        cm.esdf3d_origin = _attr_array(f["esdf3d"], "origin_xyz", f"{where}:esdf3d", 3).astype(
            np.float64
        )
        voxel = float(_attr_array(f["esdf3d"], "voxel_m", f"{where}:esdf3d", None).reshape(()))
        if not voxel > 0:
            raise _bad(f"{where}:esdf3d", "voxel_m", "must be positive", voxel)
        cm.esdf3d_voxel_m = voxel
    if "trajectory_xyz" in f:
        d = f["trajectory_xyz"]
        if not hasattr(d, "shape") or len(d.shape) != 2 or d.shape[1] != 3:
            raise _bad(
                where, "trajectory_xyz", "must be an (N, 3) array", getattr(d, "shape", None)
            )
        traj = _layer(d, where, "trajectory_xyz", None, 2).astype(np.float64)
        if not np.isfinite(traj).all():
            raise _bad(where, "trajectory_xyz", "has non-finite values")
        cm.trajectory_xyz = traj
    return cm
