"""Compiled fusion kernels (numba): one pass per pixel into an open-addressing voxel table.

Imported only by :mod:`ipmap.fusion.voxels` when it fuses, so that ``import ipmap`` and the CLI's
start-up never pay for numba. ``cache=True`` keeps the machine code on disk next to this file
(or under ``NUMBA_CACHE_DIR``), so only the first run on a machine compiles.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Marks a free slot; packed keys are never negative (see ``ipmap.fusion.voxels.pack_keys``).
EMPTY = -1
_BITS = 21
_OFFSET = float(1 << (_BITS - 1))
#: Fibonacci hashing: the key times 2^64 / golden ratio, top bits as the slot.
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@njit(cache=True, nogil=True)
def _find(keys: np.ndarray, key: int, shift: np.uint64) -> int:
    """Slot of ``key``, or ``-1 - slot`` of the free slot where it belongs (linear probing).
    ``keys`` is the table viewed as int64: column 0 holds the keys."""
    mask = keys.shape[0] - 1
    i = np.int64((np.uint64(key) * _GOLDEN) >> shift)
    while True:
        k = keys[i, 0]
        if k == key:
            return i
        if k == EMPTY:
            return -1 - i
        i = (i + 1) & mask


@njit(cache=True, nogil=True)
def _claim(keys: np.ndarray, key: int, shift: np.uint64) -> int:
    """The slot of ``key``; a new key is written into its free slot, returned as ``-1 - slot``
    (so that the caller counts it)."""
    slot = _find(keys, key, shift)
    if slot < 0:
        keys[-1 - slot, 0] = key
    return slot


@njit(cache=True, nogil=True)
def frame_runs(depth, coef, s, lo, hi, row_keys, out_keys, out_vals):
    """The voxel runs of every pixel of ``depth`` whose value lies in [lo, hi], for the
    decoding threads (no table): returns (runs, pixels they hold).

    A pixel (u, v) with value d lands at world coordinate d * (a_k u + b_k(v)) + t_k on axis k,
    with ``coef[k] = (a_k, b_k(0), db_k/dv, t_k)``; its voxel is floor(w / s). Pixels of one
    image row that fall in one voxel form a run whose point sum is a_k sum(u d) + b_k(v)
    sum(d) + t_k n: each run gives its key (``out_keys``) and that sum with its pixel count
    (``out_vals`` rows: x, y, z, n), which :func:`add_runs` adds to the voxel's slot, one
    look-up per run. For integer depth the run sums of d and u d are exact integers (below
    2^53). The outputs have room for a run per pixel. (A per-column cache of the previous
    row's slots, and a frame-local table in the L2 cache, both measured slower than looking
    every run up in the table.)
    """
    h, w = depth.shape
    a0, a1, a2 = coef[0, 0], coef[1, 0], coef[2, 0]
    t0, t1, t2 = coef[0, 3], coef[1, 3], coef[2, 3]
    n_runs = 0
    n_added = 0
    for v in range(h):
        b0 = coef[0, 1] + coef[0, 2] * v
        b1 = coef[1, 1] + coef[1, 2] * v
        b2 = coef[2, 1] + coef[2, 2] * v
        row = depth[v]
        for u in range(w):
            d = np.float64(row[u])
            ok = (d >= lo) & (d <= hi)
            fu = np.float64(u)
            ix = np.int32((d * (a0 * fu + b0) + t0) / s + _OFFSET)
            iy = np.int32((d * (a1 * fu + b1) + t1) / s + _OFFSET)
            iz = np.int32((d * (a2 * fu + b2) + t2) / s + _OFFSET)
            key = (np.int64(ix) << 42) | (np.int64(iy) << 21) | np.int64(iz)
            row_keys[u] = key if ok else EMPTY
        u = 0
        while u < w:
            key = row_keys[u]
            if key == EMPTY:
                u += 1
                continue
            u0 = u
            sum_d = 0.0
            sum_ud = 0.0
            while u < w and row_keys[u] == key:
                d = np.float64(row[u])
                sum_d += d
                sum_ud += d * u
                u += 1
            n = u - u0
            out_keys[n_runs] = key
            out_vals[n_runs, 0] = a0 * sum_ud + b0 * sum_d + t0 * n
            out_vals[n_runs, 1] = a1 * sum_ud + b1 * sum_d + t1 * n
            out_vals[n_runs, 2] = a2 * sum_ud + b2 * sum_d + t2 * n
            out_vals[n_runs, 3] = n
            n_runs += 1
            n_added += n
    return n_runs, n_added


@njit(cache=True, nogil=True)
def add_runs(table, state, run_keys, run_vals):
    """Add each run's sums to its key's slot, in order (the thread that owns the table).

    The table has one 40-byte record per slot, (key, sum x, sum y, sum z, count), the key's
    bits stored in the float64 column 0: a look-up touches one cache line (two where a
    record straddles them), not one in a key array and another in a value array (measured
    5-15 % faster). ``state`` is (voxels used, hash shift); the caller keeps room for every
    new voxel."""
    keys = table.view(np.int64)
    shift = np.uint64(state[1])
    used = state[0]
    for i in range(run_keys.size):
        slot = _claim(keys, run_keys[i], shift)
        used += slot < 0
        slot = slot if slot >= 0 else -1 - slot
        for k in range(4):
            table[slot, 1 + k] += run_vals[i, k]
    state[0] = used


@njit(cache=True, nogil=True)
def add_points(table, state, point_keys, points):
    """Add (N, 3) points with their packed voxel keys to the table (one slot per key)."""
    keys = table.view(np.int64)
    shift = np.uint64(state[1])
    used = state[0]
    for i in range(point_keys.size):
        slot = _claim(keys, point_keys[i], shift)
        used += slot < 0
        slot = slot if slot >= 0 else -1 - slot
        for k in range(3):
            table[slot, 1 + k] += points[i, k]
        table[slot, 4] += 1.0
    state[0] = used


@njit(cache=True, nogil=True)
def rehash(table, new_table, new_shift):
    """Move every entry of ``table`` into the empty ``new_table``."""
    keys = table.view(np.int64)
    new_keys = new_table.view(np.int64)
    shift = np.uint64(new_shift)
    for i in range(keys.shape[0]):
        if keys[i, 0] != EMPTY:
            slot = -1 - _find(new_keys, keys[i, 0], shift)
            for k in range(5):
                new_table[slot, k] = table[i, k]


@njit(cache=True, nogil=True)
def compact(table, n):
    """The n used entries of the table, in slot order: (keys (n,), sums and counts (n, 4))."""
    keys = table.view(np.int64)
    out_keys = np.empty(n, np.int64)
    out_vals = np.empty((n, 4), np.float64)
    j = 0
    for i in range(keys.shape[0]):
        if keys[i, 0] != EMPTY:
            out_keys[j] = keys[i, 0]
            for k in range(4):
                out_vals[j, k] = table[i, 1 + k]
            j += 1
    return out_keys, out_vals


@njit(cache=True, nogil=True)
def gather_centroids(keys, vals, order, min_points):
    """The voxels ``order`` lists (indices into ``compact``'s output) that hold at least
    ``min_points`` points, in that order: (centroids (M, 3), counts (M,), voxel coordinates
    (M, 3)), in one pass instead of numpy's several gathers of the (n, 4) rows."""
    m = 0
    for i in range(order.size):
        if vals[order[i], 3] >= min_points:
            m += 1
    pts = np.empty((m, 3), np.float64)
    counts = np.empty(m, np.int64)
    vox = np.empty((m, 3), np.int64)
    mask = (1 << _BITS) - 1
    off = 1 << (_BITS - 1)
    j = 0
    for i in range(order.size):
        o = order[i]
        c = vals[o, 3]
        if c >= min_points:
            for k in range(3):
                pts[j, k] = vals[o, k] / c
            counts[j] = np.int64(c)
            key = keys[o]
            vox[j, 0] = ((key >> (2 * _BITS)) & mask) - off
            vox[j, 1] = ((key >> _BITS) & mask) - off
            vox[j, 2] = (key & mask) - off
            j += 1
    return pts, counts, vox
