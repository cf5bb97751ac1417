"""Euclidean signed distance fields measured to the fused surface (2-D and 3-D).

Distances are exact Euclidean transforms on the grid (Felzenszwalb-Huttenlocher lower
envelopes, one pass per axis, compiled in C or numba and run in parallel over grid lines) that
also return each cell's nearest occupied cell (the feature transform). Every occupied cell
carries a point inside it: where the surface actually is (the mean of the fused points that
fell in it, or a sub-cell edge). The positive distance of a free cell is measured from its
centre to those points: the nearest occupied cell's point, refined over the occupied cells
around it, so the distance is to the surface and not to a cell centre.

Signs: positive outside, negative in ``inside`` cells (occupied cells and whatever the caller
infers to be solid), where the value is minus the distance to the nearest cell that is not
inside, less half a cell.
"""

from __future__ import annotations

import functools
import os
from types import SimpleNamespace

import numpy as np

from ipmap import _native
from ipmap.errors import ConfigError

#: numba.prange once the kernels are compiled (see :func:`numba_module`); plain range before,
#: so that importing this module does not import numba (0.5-1 s).
prange = range


@functools.cache
def numba_module():
    """numba, imported on first use and set up for ipmap's kernels."""
    try:
        import numba
    except ImportError as exc:  # pragma: no cover - a hard dependency
        raise ImportError("ipmap needs numba (pip install numba)") from exc
    # numba probes TBB first and warns when the system's copy is too old; OpenMP (then
    # numba's own work queue) runs these loops as well, so try those first, with OpenMP's
    # threads sleeping rather than spinning when idle (spinning threads starve a busy 2-core
    # machine). Explicit NUMBA_THREADING_LAYER(_PRIORITY) / OMP_WAIT_POLICY settings win.
    if "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
        # numba.config sets its attributes from the environment at import time: mypy sees none.
        numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]  # type: ignore[attr-defined]
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return numba


def _envelope_py(f, n, out_d, out_arg, v, z):
    """1-D squared distance transform of sampled function f (lower envelope of parabolas
    rooted at the finite samples). Writes the squared distance and the sample it comes from;
    no finite sample leaves +inf and -1."""
    k = -1
    for q in range(n):
        fq = f[q]
        if fq == np.inf:
            continue
        if k < 0:
            k = 0
            v[0] = q
            z[0] = -np.inf
            z[1] = np.inf
            continue
        while True:
            p = v[k]
            s = ((fq + q * q) - (f[p] + p * p)) / (2.0 * q - 2.0 * p)
            if s <= z[k]:
                k -= 1
                if k < 0:
                    break
            else:
                break
        if k < 0:
            k = 0
            v[0] = q
            z[0] = -np.inf
            z[1] = np.inf
        else:
            k += 1
            v[k] = q
            z[k] = s
            z[k + 1] = np.inf
    if k < 0:
        for q in range(n):
            out_d[q] = np.inf
            out_arg[q] = -1
        return
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        p = v[k]
        out_d[q] = (q - p) * (q - p) + f[p]
        out_arg[q] = p


_envelope = _envelope_py  # the compiled version once _kernels() ran


def _feature_transform_py(occ):
    """Squared distance (cells) and linear index of the nearest True cell, for a 3-D bool
    array (a 2-D one is passed with a trailing axis of 1)."""
    nx, ny, nz = occ.shape
    d = np.empty((nx, ny, nz), np.float32)
    feat = np.empty((nx, ny, nz), np.int32)
    # axis 2 (contiguous): a forward and a backward scan
    for i in prange(nx):
        for j in range(ny):
            last = -1
            for k in range(nz):
                if occ[i, j, k]:
                    last = k
                if last >= 0:
                    d[i, j, k] = (k - last) * (k - last)
                    feat[i, j, k] = (i * ny + j) * nz + last
                else:
                    d[i, j, k] = np.inf
                    feat[i, j, k] = -1
            last = -1
            for k in range(nz - 1, -1, -1):
                if occ[i, j, k]:
                    last = k
                if last >= 0 and (k - last) * (k - last) < d[i, j, k]:
                    d[i, j, k] = (k - last) * (k - last)
                    feat[i, j, k] = (i * ny + j) * nz + last
    # axis 1
    if ny > 1:
        for i in prange(nx):
            f = np.empty(ny, np.float64)
            od = np.empty(ny, np.float64)
            oa = np.empty(ny, np.int64)
            fe = np.empty(ny, np.int32)
            v = np.empty(ny, np.int64)
            zz = np.empty(ny + 1, np.float64)
            for k in range(nz):
                for j in range(ny):
                    f[j] = d[i, j, k]
                    fe[j] = feat[i, j, k]
                _envelope(f, ny, od, oa, v, zz)
                for j in range(ny):
                    d[i, j, k] = od[j]
                    feat[i, j, k] = fe[oa[j]] if oa[j] >= 0 else -1
    # axis 0
    if nx > 1:
        for j in prange(ny):
            f = np.empty(nx, np.float64)
            od = np.empty(nx, np.float64)
            oa = np.empty(nx, np.int64)
            fe = np.empty(nx, np.int32)
            v = np.empty(nx, np.int64)
            zz = np.empty(nx + 1, np.float64)
            for k in range(nz):
                for i in range(nx):
                    f[i] = d[i, j, k]
                    fe[i] = feat[i, j, k]
                _envelope(f, nx, od, oa, v, zz)
                for i in range(nx):
                    d[i, j, k] = od[i]
                    feat[i, j, k] = fe[oa[i]] if oa[i] >= 0 else -1
    return d, feat


def _surface_distance_py(d2, feat, occ, sub, band2):
    """Distance (cells) from each cell centre to the surface points ``sub`` (cell offsets,
    (nx, ny, nz, 3), of the occupied cells): the nearest occupied cell's point, and within
    ``band2`` (squared cells) of the surface the best of the occupied cells around it."""
    nx, ny, nz = occ.shape
    out = np.empty((nx, ny, nz), np.float32)
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                f = feat[i, j, k]
                if f < 0:
                    out[i, j, k] = np.inf
                    continue
                fk = f % nz
                fj = (f // nz) % ny
                fi = f // (nz * ny)
                if d2[i, j, k] > band2:
                    a = fi + sub[fi, fj, fk, 0] - i
                    b = fj + sub[fi, fj, fk, 1] - j
                    c = fk + sub[fi, fj, fk, 2] - k
                    out[i, j, k] = np.sqrt(a * a + b * b + c * c)
                    continue
                best = np.inf
                for di in range(-1, 2):
                    ii = fi + di
                    if ii < 0 or ii >= nx:
                        continue
                    for dj in range(-1, 2):
                        jj = fj + dj
                        if jj < 0 or jj >= ny:
                            continue
                        for dk in range(-1, 2):
                            kk = fk + dk
                            if kk < 0 or kk >= nz or not occ[ii, jj, kk]:
                                continue
                            a = ii + sub[ii, jj, kk, 0] - i
                            b = jj + sub[ii, jj, kk, 1] - j
                            c = kk + sub[ii, jj, kk, 2] - k
                            e = a * a + b * b + c * c
                            if e < best:
                                best = e
                out[i, j, k] = np.sqrt(best)
    return out


# Each kernel is compiled twice: serial for map-sized grids, where thread start-up and a
# loaded machine's contention cost more than they bring, and parallel over grid lines for
# volumes (the 3-D ESDF), where the second core pays.
_PARALLEL_CELLS = 4_000_000


@functools.cache
def _kernels() -> SimpleNamespace:
    """(serial, parallel) kernels, loaded on first use: C (:mod:`ipmap.maps._ckernels`, a
    millisecond, threads over grid lines) where ipmap's install built them, else numba's
    (0.3-0.5 s to load); see :mod:`ipmap._native`."""
    from ipmap.maps import _ckernels as C

    if _native.use_c(C.load, "map kernels"):
        return SimpleNamespace(
            ft=(C.feature_transform, functools.partial(C.feature_transform, parallel=True)),
            sd=(C.surface_distance, functools.partial(C.surface_distance, parallel=True)),
        )
    numba = numba_module()
    g = globals()
    g["prange"] = numba.prange
    g["_envelope"] = numba.njit(cache=True, inline="always")(_envelope_py)
    jit, par = numba.njit(cache=True), numba.njit(cache=True, parallel=True)
    return SimpleNamespace(
        ft=(jit(_feature_transform_py), par(_feature_transform_py)),
        sd=(jit(_surface_distance_py), par(_surface_distance_py)),
    )


def _feature_transform(occ: np.ndarray):
    """Squared distance (cells, float32) and linear index (int32) of the nearest True cell of
    a 3-D bool array."""
    return _kernels().ft[occ.size > _PARALLEL_CELLS](occ)


def _surface_distance(d2, feat, occ, sub, band2):
    return _kernels().sd[occ.size > _PARALLEL_CELLS](d2, feat, occ, sub, band2)


def distance_and_nearest(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance in cells, linear index of the nearest True cell; -1 when there is none) for a
    2-D or 3-D bool array."""
    m = np.ascontiguousarray(mask, dtype=np.bool_)
    m3 = m[..., None] if m.ndim == 2 else m
    d2, feat = _feature_transform(m3)
    return np.sqrt(d2).reshape(m.shape), feat.reshape(m.shape)


def signed_distance(
    obstacle: np.ndarray,
    spacing_m: float,
    surface_offset: np.ndarray | None = None,
    inside: np.ndarray | None = None,
    band_cells: float = 4.0,
    depth_to_surface: bool = False,
) -> np.ndarray:
    """Signed distance (metres) in a 2-D or 3-D grid of cubic cells.

    ``obstacle``: cells holding surface. ``surface_offset`` (shape + (ndim,)): where in each
    obstacle cell the surface is, as an offset from the cell centre in cells (within +-0.5;
    default 0, the centre). ``inside`` (default ``obstacle``): the cells with a negative sign,
    a superset of ``obstacle`` (solid interiors). Outside: the distance from the cell centre to
    the nearest surface point (refined over the obstacle cells around the nearest one, within
    ``band_cells`` of the surface). Inside: minus the distance to the nearest cell that is not
    inside, less half a cell; with ``depth_to_surface``, minus the distance to the surface
    points (half a cell in obstacle cells), which saves the second transform (the 3-D ESDF,
    where the solid below the ground is most of the inside). No obstacle at all gives +inf
    everywhere.
    """
    obstacle = np.ascontiguousarray(obstacle, dtype=np.bool_)
    if obstacle.ndim not in (2, 3):
        raise ConfigError(f"signed distance needs a 2-D or 3-D grid, got {obstacle.ndim}-D")
    res = float(spacing_m)
    inside = obstacle if inside is None else np.ascontiguousarray(inside | obstacle)
    if not obstacle.any():
        return np.full(obstacle.shape, np.inf, dtype=np.float32)
    occ3 = obstacle[..., None] if obstacle.ndim == 2 else obstacle
    if (
        isinstance(surface_offset, np.ndarray)
        and surface_offset.dtype == np.float32
        and surface_offset.shape == occ3.shape + (3,)
        and surface_offset.flags.c_contiguous
    ):
        sub = surface_offset  # read only (a volume's offsets: no second copy of them)
    else:
        sub = np.zeros(occ3.shape + (3,), np.float32)
        if surface_offset is not None:
            off = np.asarray(surface_offset, dtype=np.float32)
            sub[..., : obstacle.ndim] = off.reshape(occ3.shape + (obstacle.ndim,))
    d2, feat = _feature_transform(occ3)
    outside = _surface_distance(d2, feat, occ3, sub, float(band_cells) ** 2)
    outside = outside.reshape(obstacle.shape)
    sdf = outside
    sdf *= res
    if depth_to_surface:
        np.negative(sdf, out=sdf, where=inside)  # in place: no copy of the inside's values
        sdf[obstacle] = -0.5 * res
        return sdf
    if inside.all():
        sdf[:] = -np.inf
        return sdf
    d_in, _ = distance_and_nearest(~inside)
    sdf[inside] = -(d_in[inside] - 0.5) * res
    return sdf


def voxel_surface(
    points: np.ndarray,
    voxel_m: float,
    lo_v: np.ndarray,
    shape: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(occupied (shape) bool, mean point offset from the voxel centre in voxels,
    shape + (3,)) of the points falling in the voxel box that starts at integer voxel
    ``lo_v``."""
    v = np.floor(np.asarray(points, dtype=np.float64) / voxel_m).astype(np.int64) - lo_v
    ok = np.all((v >= 0) & (v < shape), axis=1)
    v = v[ok]
    p = points[ok]
    n = int(np.prod(shape))
    lin = (v[:, 0] * shape[1] + v[:, 1]) * shape[2] + v[:, 2]
    # Sums over the occupied voxels only (a volume has 20-50x more voxels than points): the
    # same sums, in the same point order per voxel, as a bincount over the whole volume.
    cells, inverse, cnt = np.unique(lin, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    occ = np.zeros(n, bool)
    occ[cells] = True
    off = np.zeros((n, 3), np.float32)
    for a in range(3):
        s = np.bincount(
            inverse, weights=p[:, a] / voxel_m - (v[:, a] + lo_v[a] + 0.5), minlength=len(cells)
        )
        off[cells, a] = np.clip(s / cnt, -0.5, 0.5)
    return occ.reshape(tuple(shape)), off.reshape(tuple(shape) + (3,))


def esdf_3d(
    voxel_coords: np.ndarray | None,
    voxel_m: float,
    lo_xyz: np.ndarray,
    hi_xyz: np.ndarray,
    max_bytes: int = 2 * 1024**3,
    points: np.ndarray | None = None,
    inside_fn=None,
) -> tuple[np.ndarray, np.ndarray]:
    """3-D signed distance over the box [lo, hi] (metres).

    Occupied voxels are ``voxel_coords`` (integer coords of ``floor(p / voxel_m)``) or, with
    ``points``, the voxels the points fall in, whose mean positions are then the surface.
    ``inside_fn(centres_z_m (nz,), origin, shape) -> bool (shape)`` may add solid voxels
    (negative sign). Returns (sdf (nx, ny, nz) float32, world centre of voxel 0).
    """
    lo_v = np.floor(np.asarray(lo_xyz) / voxel_m).astype(np.int64)
    hi_v = np.floor(np.asarray(hi_xyz) / voxel_m).astype(np.int64)
    shape = hi_v - lo_v + 1
    n = int(np.prod(shape))
    per_voxel = 1 + 4 + 4 + 4 + 12  # occupancy, squared distance, feature, result, offsets
    if n * per_voxel > max_bytes:
        raise ConfigError(
            f"3-D ESDF of {shape[0]}x{shape[1]}x{shape[2]} voxels needs "
            f"{n * per_voxel / 1e9:.1f} GB; use a coarser resolution or a "
            f"smaller volume"
        )
    origin = (lo_v + 0.5) * voxel_m
    if points is not None:
        occ, off = voxel_surface(points, voxel_m, lo_v, shape)
    else:
        if voxel_coords is None:
            raise ValueError("esdf_3d needs voxel_coords or points")
        occ = np.zeros(tuple(shape), dtype=bool)
        v = voxel_coords - lo_v
        ok = np.all((v >= 0) & (v < shape), axis=1)
        occ[v[ok, 0], v[ok, 1], v[ok, 2]] = True
        off = None
    inside = inside_fn(origin, tuple(int(s) for s in shape)) | occ if inside_fn else None
    sdf = signed_distance(occ, voxel_m, off, inside, depth_to_surface=True)
    return sdf, origin


__all__ = ["distance_and_nearest", "esdf_3d", "numba_module", "signed_distance", "voxel_surface"]
