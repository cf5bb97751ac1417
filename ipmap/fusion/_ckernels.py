"""The fusion kernels compiled from C (``_cfusion.c``), with the interface of their numba
twins in :mod:`ipmap.fusion._kernels`: the same functions, arguments and results, and the
same voxel table bit for bit.

Loading them takes about a millisecond where numba's import and first call take 0.25-0.5 s,
which every ``ipmap fuse`` and ``build-cost-map`` would pay. ``ipmap`` builds the library when
it is installed, if a C compiler is there; :func:`load` returns None when it is not (then
numba's kernels run). ctypes releases the GIL for each call, so one thread integrates while
others decode.

The arguments are checked here (dtype, layout, shape, writability, room in the table) before
any pointer reaches C, and C reports a table without a free slot instead of searching it
forever. The library needs no Python headers: it is never imported as a module, only found
(``importlib.util.find_spec``) and loaded with ctypes (:mod:`ipmap._native`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ipmap._native import F64 as _D
from ipmap._native import I64 as _I
from ipmap._native import P as _P
from ipmap._native import array, load_library, pieces, run_pieces
from ipmap._native import ptr as _ptr

#: Marks a free slot (see :mod:`ipmap.fusion._kernels`).
EMPTY = -1

_SIGNATURES = {
    "frame_runs_uint16_t": (_I, [_P, _I, _I, _P, _D, _D, _D, _P, _P, _P, _P]),
    "frame_runs_float": (_I, [_P, _I, _I, _P, _D, _D, _D, _P, _P, _P, _P]),
    "add_runs": (_I, [_P, _I, _P, _P, _P, _I]),
    "add_points": (_I, [_P, _I, _P, _P, _P, _I]),
    "rehash": (_I, [_P, _I, _P, _I, _I]),
    "compact": (_I, [_P, _I, _I, _P, _P]),
    "count_at_least": (_I, [_P, _P, _I, _D]),
    "gather_centroids": (None, [_P, _P, _P, _I, _D, _P, _P, _P]),
    "knn_cell_table": (_I, [_P, _I, _P, _I, _I]),
    "knn_distances": (
        _I,
        [_P, _P, _I, _D, _P, _P, _P, _P, _I, _I, _I, _I, _I, _P],
    ),
    "knn_brute": (_I, [_P, _I, _I, _P, _I, _P]),
}
_lib: Any = None  # the ctypes library once loaded


def load() -> bool:
    """Load the compiled library; False when it was not built (or cannot be loaded)."""
    global _lib
    if _lib is None:
        _lib = load_library("ipmap.fusion._cfusion", _SIGNATURES)
    return _lib is not None


def _table(
    table: np.ndarray, state: np.ndarray | None = None, written: bool = True
) -> tuple[int, int]:
    cap = table.shape[0]
    if cap & (cap - 1):
        raise ValueError("voxel table: its slot count must be a power of two")
    p = _ptr(table, np.float64, "voxel table", 2, 5, written=written)
    if state is not None:
        _ptr(state, np.int64, "table state", 1, written=True)
        if state.size != 2 or not 0 < state[1] < 64 or cap != 1 << (64 - int(state[1])):
            raise ValueError("table state: (voxels used, hash shift) must match the table")
        if not 0 <= state[0] < cap:
            raise ValueError("table state: the count of voxels used is out of range")
    return p, cap


def _room(state: np.ndarray, new: int, cap: int) -> None:
    # The caller keeps room for every new voxel (the C probe loop also stops after a full
    # round, should a table be fuller than its state says).
    if int(state[0]) + new >= cap:
        raise ValueError("voxel table: no room kept for this many new voxels")


def _no_slot(status: int) -> None:
    if status < 0:
        raise ValueError("voxel table: no free slot left (fuller than its state says)")


def _frame_args(depth, coef, s, lo, hi):
    if depth.dtype not in (np.uint16, np.float32):
        raise TypeError("depth: uint16 or float32 images only")
    coef = np.ascontiguousarray(coef, dtype=np.float64)
    if coef.shape != (3, 4) or not np.isfinite(coef).all():
        raise ValueError("coef: (3, 4) finite values expected")
    s, lo, hi = (float(v) for v in (s, lo, hi))
    if not (np.isfinite(s) and s > 0) or np.isnan(lo) or np.isnan(hi):
        raise ValueError("voxel size must be positive and finite, the depth range a number")
    return coef


def frame_runs(depth, coef, s, lo, hi, row_keys, out_keys, out_vals) -> tuple[int, int]:
    """See :func:`ipmap.fusion._kernels.frame_runs`."""
    depth = array(depth, "depth", 2)
    for a, what in ((row_keys, "row_keys"), (out_keys, "out_keys"), (out_vals, "out_vals")):
        array(a, what, 2 if what == "out_vals" else 1)
    coef = _frame_args(depth, coef, s, lo, hi)
    h, w = depth.shape
    if row_keys.shape[0] < 4 * w:  # the C kernel's row scratch (the numba one uses w)
        raise ValueError("row_keys: room for 4 values per image column is needed")
    if out_keys.shape[0] < h * w or out_vals.shape[0] < h * w:
        raise ValueError("out_keys, out_vals: room for a run per pixel is needed")
    fn = _lib.frame_runs_uint16_t if depth.dtype == np.uint16 else _lib.frame_runs_float
    n_pixels = np.zeros(1, np.int64)
    n_runs = fn(
        _ptr(depth, depth.dtype, "depth", 2),
        h,
        w,
        coef.ctypes.data,
        float(s),
        float(lo),
        float(hi),
        _ptr(row_keys, np.int64, "row_keys", 1, written=True),
        _ptr(out_keys, np.int64, "out_keys", 1, written=True),
        _ptr(out_vals, np.float64, "out_vals", 2, 4, written=True),
        n_pixels.ctypes.data,
    )
    return int(n_runs), int(n_pixels[0])


def _add_keyed(fn, table, state, keys, rows, cols: int, what: tuple[str, str]) -> None:
    """One row of ``cols`` values per key into the table (``add_runs``, ``add_points``)."""
    tp, cap = _table(table, state)
    n = len(array(keys, what[0], 1))
    array(rows, what[1])
    _room(state, n, cap)
    if n and keys.min() < 0:  # packed keys never are; -1 would mark a free slot
        raise ValueError(f"{what[0]}: a negative key")
    if rows.shape != (n, cols):
        raise ValueError(f"{what[1]}: (N, {cols}) expected, one row per key")
    keys_p = _ptr(keys, np.int64, what[0], 1)
    _no_slot(fn(tp, cap, state.ctypes.data, keys_p, _ptr(rows, np.float64, what[1], 2, cols), n))


def add_runs(table, state, run_keys, run_vals) -> None:
    """See :func:`ipmap.fusion._kernels.add_runs`."""
    _add_keyed(_lib.add_runs, table, state, run_keys, run_vals, 4, ("run_keys", "run_vals"))


def add_points(table, state, point_keys, points) -> None:
    """See :func:`ipmap.fusion._kernels.add_points`."""
    _add_keyed(_lib.add_points, table, state, point_keys, points, 3, ("point_keys", "points"))


def rehash(table, new_table, new_shift) -> None:
    """See :func:`ipmap.fusion._kernels.rehash`."""
    tp, cap = _table(table, written=False)
    np_, new_cap = _table(new_table)
    if not 0 < int(new_shift) < 64 or new_cap != 1 << (64 - int(new_shift)):
        raise ValueError("new_shift does not match the new table")
    # growing is the only use: an empty table, no smaller, has a slot for every entry
    if new_cap < cap or np.any(new_table.view(np.int64)[:, 0] != EMPTY):
        raise ValueError("rehash: the new table must be empty and at least as large")
    if _lib.rehash(tp, cap, np_, new_cap, int(new_shift)) < 0:
        raise ValueError("rehash: the table holds a key twice (a corrupt table)")


def compact(table, n):
    """See :func:`ipmap.fusion._kernels.compact`."""
    tp, cap = _table(table, written=False)
    n = int(n)
    keys = np.empty(n, np.int64)
    vals = np.empty((n, 4), np.float64)
    if _lib.compact(tp, cap, n, keys.ctypes.data, vals.ctypes.data) != n:
        raise ValueError("compact: n is not the table's number of used slots")
    return keys, vals


def gather_centroids(keys, vals, order, min_points):
    """See :func:`ipmap.fusion._kernels.gather_centroids`."""
    n = len(order)
    kp = _ptr(keys, np.int64, "keys", 1)
    vp = _ptr(vals, np.float64, "vals", 2, 4)
    order = np.ascontiguousarray(order, dtype=np.int64)
    if order.ndim != 1:
        raise ValueError("order: a 1-D array of indices is needed")
    if n and (order.min() < 0 or order.max() >= len(keys) or len(vals) != len(keys)):
        raise ValueError("order: indices outside keys")
    # In pieces on all cores (random reads of a table of 0.5 M+ voxels): each piece's output
    # starts where the kept voxels of the pieces before it end.
    parts = pieces(0, n, parallel=n >= 1 << 16)
    op, lo = order.ctypes.data, float(min_points)
    kept = run_pieces(lambda a, b: int(_lib.count_at_least(vp, op + 8 * a, b - a, lo)), parts)
    starts = np.concatenate([[0], np.cumsum(kept)]).astype(np.int64)
    m = int(starts[-1])
    pts = np.empty((m, 3), np.float64)
    counts = np.empty(m, np.int64)
    vox = np.empty((m, 3), np.int64)
    pp, cp, xp = pts.ctypes.data, counts.ctypes.data, vox.ctypes.data
    at = {a: int(j) for (a, _), j in zip(parts, starts, strict=False)}
    run_pieces(
        lambda a, b: _lib.gather_centroids(
            kp, vp, op + 8 * a, b - a, lo, pp + 24 * at[a], cp + 8 * at[a], xp + 24 * at[a]
        ),
        parts,
    )
    return pts, counts, vox


#: Cells per axis the grid of :func:`knn_distances` may span (packed like voxel keys).
KNN_MAX_CELLS = 1 << 20


def knn_grid(pts: np.ndarray, k: int) -> tuple | None:
    """The grid :func:`knn_distances` searches: cells sized so that an occupied cell holds
    about k / 2 points (a few passes of np.unique), the points sorted by cell. None where the
    cloud spans more than :data:`KNN_MAX_CELLS` cells on an axis (the caller uses a k-d
    tree then)."""
    pts = np.ascontiguousarray(pts, dtype=np.float64)
    n = len(pts)
    if pts.ndim != 2 or pts.shape[1] != 3 or n == 0 or not np.isfinite(pts).all():
        return None
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float(np.max(hi - lo))
    h = max(extent / max(n, 1) ** (1 / 3), 1e-9) if extent > 0 else 1.0

    def cell_keys_of(h: float) -> tuple[np.ndarray, np.ndarray]:
        # cells from 1: a ring around a point never wraps below 0
        cells = np.floor((pts - lo) / h).astype(np.int64) + 1
        return cells, (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]

    for _ in range(4):  # per cell count ~ h^2 on a surface, h^3 in a volume
        if extent / h >= KNN_MAX_CELLS - 2:
            return None
        per_cell = n / len(np.unique(cell_keys_of(h)[1]))
        if 0.25 * k <= per_cell <= k:
            break
        h *= (0.5 * k / per_cell) ** 0.5
    if extent / h >= KNN_MAX_CELLS - 2:
        return None
    cells, keys = cell_keys_of(h)
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    cell_keys, start, count = np.unique(keys, return_index=True, return_counts=True)
    return order, pts[order], np.ascontiguousarray(cells[order]), h, cell_keys, start, count


#: Isolated points times points up to which :func:`knn_brute` answers them (about 0.1 s on
#: one core); beyond, a k-d tree does (importing scipy.spatial takes 0.07 s).
KNN_BRUTE_PAIRS = 50_000_000


def knn_brute(pts: np.ndarray, k: int, queries: np.ndarray) -> np.ndarray:
    """The k smallest distances (ascending) from each of the points ``pts[queries]`` to all
    of ``pts`` (itself included), summed as cKDTree sums them; one row per query."""
    pp = _ptr(array(pts, "pts", 2), np.float64, "pts", 2, cols=3)
    q = np.ascontiguousarray(queries, dtype=np.int64)
    n, k = len(pts), int(k)
    if not 0 < k <= n:
        raise ValueError("k: between 1 and the number of points")
    if q.ndim != 1 or (len(q) and (q.min() < 0 or q.max() >= n)):
        raise ValueError("queries: indices of points are needed")
    out = np.empty((len(q), k), np.float64)
    if len(q) == 0:
        return out

    def run(a: int, b: int) -> int:
        return int(_lib.knn_brute(pp, n, k, q[a:].ctypes.data, b - a, out[a:].ctypes.data))

    if any(status < 0 for status in run_pieces(run, pieces(0, len(q), parallel=len(q) > 1))):
        raise MemoryError("knn: out of memory")
    return out


def knn_mean_distances(pts: np.ndarray, k: int, chunk: int = 16_384) -> np.ndarray | None:
    """Per point, the mean distance to its k nearest points (itself included), computed as
    scipy's cKDTree query and numpy's mean do it, bit for bit; a chunk of queries at a time
    (bounded memory), on all cores. None where the grid cannot hold the cloud (the caller
    uses a k-d tree then)."""
    k = int(k)
    if not 0 < k <= len(pts):
        raise ValueError("k: between 1 and the number of points")
    grid = knn_grid(pts, k)
    if grid is None:
        return None
    order, spts, cells, h, cell_keys, start, count = grid
    n = len(spts)
    cap = 1 << max(4, (2 * len(cell_keys)).bit_length())
    shift = 64 - (cap.bit_length() - 1)
    table = np.empty(cap, np.int64)
    ck = np.ascontiguousarray(cell_keys, np.int64)
    st = np.ascontiguousarray(start, np.int64)
    ct = np.ascontiguousarray(count, np.int64)
    if _lib.knn_cell_table(ck.ctypes.data, len(ck), table.ctypes.data, cap, shift) < 0:
        raise ValueError("knn: no free slot in the cell table")
    # an isolated point's rings would grow as their cube: beyond this many, the caller's
    # k-d tree answers it
    max_ring = 6
    out = np.empty((min(chunk, n), k), np.float64)
    avg = np.empty(n, np.float64)
    tree: Any = None
    for c0 in range(0, n, chunk):
        c1 = min(n, c0 + chunk)

        def run(q0: int, q1: int, c0: int = c0) -> int:
            return int(
                _lib.knn_distances(
                    spts.ctypes.data,
                    cells.ctypes.data,
                    k,
                    float(h),
                    ck.ctypes.data,
                    st.ctypes.data,
                    ct.ctypes.data,
                    table.ctypes.data,
                    cap,
                    shift,
                    max_ring,
                    q0,
                    q1,
                    out[q0 - c0 :].ctypes.data,
                )
            )

        if any(status < 0 for status in run_pieces(run, pieces(c0, c1, parallel=True))):
            raise MemoryError("knn: out of memory")
        block = out[: c1 - c0]
        isolated = np.flatnonzero(np.isnan(block[:, 0]))
        if len(isolated) and len(isolated) * n <= KNN_BRUTE_PAIRS:
            # a few points far from the rest: against every point
            block[isolated] = knn_brute(spts, k, c0 + isolated)
        elif len(isolated):  # many: scipy's k-d tree
            if tree is None:
                from scipy.spatial import cKDTree

                tree = cKDTree(spts)
            dist, _ = tree.query(spts[c0 + isolated], k=k, workers=-1)
            block[isolated] = dist.reshape(len(isolated), -1)
        # numpy's mean of each row, as after a cKDTree query: the same sums, the same order
        avg[order[c0:c1]] = block.mean(axis=1)
    return avg
