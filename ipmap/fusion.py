"""Streaming fusion of depth frames into a voxel map.

A few consecutive frames at a time are reduced to (voxel key, point sum, point count)
triples, which are merged into one sorted table of occupied voxels. Memory therefore grows
with the mapped volume (occupied voxels), never with the number of frames or raw points.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from ipmap.atomic import temp_path
from ipmap.camera import Camera
from ipmap.config import FusionConfig
from ipmap.errors import DataError
from ipmap.frames import Sequence, ordered_map

#: Voxel coordinates are packed into one int64 key, 21 bits per axis (+-2^20 voxels).
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def pack_keys(vox: np.ndarray) -> np.ndarray:
    """(N, 3) int voxel coordinates -> (N,) int64 keys; order is lexicographic in (x, y, z)."""
    v = vox.astype(np.int64) + _OFFSET
    return (v[:, 0] << (2 * _BITS)) | (v[:, 1] << _BITS) | v[:, 2]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_keys`."""
    out = np.empty((len(keys), 3), dtype=np.int64)
    out[:, 0] = (keys >> (2 * _BITS)) & _MASK
    out[:, 1] = (keys >> _BITS) & _MASK
    out[:, 2] = keys & _MASK
    return out - _OFFSET


@dataclass
class FrameReduction:
    """One frame's (or chunk's) contribution: unique sorted voxel keys with per-voxel sums.

    ``values`` holds one row per accumulated quantity: the x, y, z sums of the points (world
    frame, metres) and the point count, so that merging is one pass per row.
    """

    keys: np.ndarray
    values: np.ndarray
    """(4, M) float64: sum x, sum y, sum z, count."""
    n_points: int


def _empty_reduction() -> FrameReduction:
    return FrameReduction(np.empty(0, np.int64), np.empty((4, 0)), 0)


def _argsort_radix32(keys: np.ndarray) -> np.ndarray:
    """Stable argsort of non-negative int32 keys as two 16-bit passes: numpy sorts 16-bit
    integers with a radix sort, about twice as fast as its comparison sort on 32 bits.
    (Gathers in this module use ``take``, a third faster than fancy indexing for 1-D.)"""
    order = np.argsort(keys.astype(np.uint16), kind="stable")
    high = (keys >> 16).astype(np.uint16)
    return order.take(np.argsort(high.take(order), kind="stable"))


def _unique_inverse(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sorted unique keys, index of each key's unique entry). For int64 keys the stable
    sort exploits the sorted runs that concatenated reductions consist of."""
    order = (_argsort_radix32(keys) if keys.dtype == np.int32
             else np.argsort(keys, kind="stable"))
    sorted_keys = keys.take(order)
    first = np.empty(sorted_keys.size, dtype=bool)
    first[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    inverse = np.empty(keys.size, dtype=np.int64)
    inverse[order] = _group_numbers(first)
    return sorted_keys[first], inverse


def _group_numbers(is_first: np.ndarray) -> np.ndarray:
    """0-based group number of each entry, given where groups start. Same as
    ``np.cumsum(is_first) - 1``, but numpy's cumsum of a bool array re-takes the GIL for
    every buffer it casts, and with two fusion threads that ran several times slower than
    with one; the cast and the integer cumsum release it."""
    numbers = is_first.astype(np.int64)
    np.cumsum(numbers, out=numbers)
    numbers -= 1
    return numbers


def _sum_by(inverse: np.ndarray, n_unique: int, rows, out: np.ndarray | None = None
            ) -> np.ndarray:
    """(len(rows), n_unique) float64 sums of each row grouped by ``inverse``; a row of None
    counts the entries."""
    out = np.empty((len(rows), n_unique)) if out is None else out
    for r, row in enumerate(rows):
        if row is not None and row.dtype != np.float64:
            # bincount converts other weights itself while holding the GIL, which stalls
            # the other fusion threads; astype releases it.
            row = row.astype(np.float64)
        out[r] = np.bincount(inverse, weights=row, minlength=n_unique)
    return out


def reduce_points(voxel_coords: np.ndarray, points: np.ndarray) -> FrameReduction:
    """Group (N, 3) points by their (N, 3) integer voxel coordinates (any order)."""
    n = len(points)
    if n == 0:
        return _empty_reduction()
    keys, inverse = _unique_inverse(pack_keys(voxel_coords))
    return FrameReduction(keys, _sum_by(inverse, keys.size, [*points.T, None]), n)


def merge_reductions(reds: list[FrameReduction]) -> FrameReduction:
    """One reduction holding the voxel sums of several."""
    reds = [r for r in reds if len(r.keys)]
    n_points = sum(r.n_points for r in reds)
    if len(reds) <= 1:
        return reds[0] if reds else _empty_reduction()
    keys, inverse = _unique_inverse(np.concatenate([r.keys for r in reds]))
    values = np.concatenate([r.values for r in reds], axis=1)
    return FrameReduction(keys, _sum_by(inverse, keys.size, list(values)), n_points)


class VoxelAccumulator:
    """A sorted table of occupied voxels with running point sums and counts.

    Adding a reduction costs a binary search of its voxels in the table, so callers add
    chunks of consecutive frames merged beforehand (they see mostly the same voxels: one
    look-up per chunk instead of one per frame). Voxels new to the table are buffered and
    merged in bulk. Memory is the table plus the buffer, both bounded by the map.
    """

    def __init__(self, voxel_size_m: float, merge_every: int = 200_000) -> None:
        self.voxel_size_m = float(voxel_size_m)
        self.keys = np.empty(0, np.int64)
        self.values = np.empty((4, 0))
        self._pending: list[FrameReduction] = []
        self._pending_n = 0
        self.merge_every = merge_every
        self.points_added = 0

    def add_reduction(self, red: FrameReduction) -> None:
        self.points_added += red.n_points
        if len(red.keys) == 0:
            return
        if len(self.keys):
            pos = np.searchsorted(self.keys, red.keys)
            np.minimum(pos, len(self.keys) - 1, out=pos)
            found = self.keys.take(pos) == red.keys
            idx = pos[found]
            for row, add in zip(self.values, red.values, strict=True):
                row[idx] += add[found]  # keys are unique within a reduction
            new = ~found
            if not new.any():
                return
            red = FrameReduction(red.keys[new], red.values[:, new], 0)
        self._pending.append(red)
        self._pending_n += len(red.keys)
        if self._pending_n >= max(self.merge_every, len(self.keys) // 4):
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        table = merge_reductions([FrameReduction(self.keys, self.values, 0), *self._pending])
        self._pending, self._pending_n = [], 0
        self.keys, self.values = table.keys, table.values

    @property
    def n_voxels(self) -> int:
        self._merge()
        return len(self.keys)

    def nbytes(self) -> int:
        return (self.keys.nbytes + self.values.nbytes
                + sum(r.keys.nbytes + r.values.nbytes for r in self._pending))

    def centroids(self, min_points: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points (M, 3) float64, counts (M,), voxel coords (M, 3)) of voxels with at least
        ``min_points`` points."""
        self._merge()
        counts = self.values[3]
        keep = counts >= min_points
        pts = (self.values[:3, keep] / counts[keep]).T
        return np.ascontiguousarray(pts), counts[keep].astype(np.int64), \
            unpack_keys(self.keys[keep])


class FrameIntegrator:
    """Back-projects frames and reduces them to voxels, touching only the valid pixels.

    A group of consecutive frames is reduced together: voxel coordinates are computed
    relative to the voxel of the group's first camera, where they span only the sensor
    range plus the group's motion, so they fit a few bits per axis (int32 keys, exact
    float32) whatever the map size; they are shifted back to global keys once per group.
    Points are summed per run of pixels in the camera frame and the run sums moved to the
    world (sum(R p + t) = R sum(p) + n t), so no per-point world coordinates are formed,
    and the runs of all the group's frames are sorted and summed per voxel at once.
    """

    def __init__(self, camera: Camera, cfg: FusionConfig) -> None:
        self.camera = camera
        self.cfg = cfg
        rx, ry = camera.ray_grid()
        # Camera ray (rx, ry, 1) per pixel, flattened: gathered at the valid pixels only.
        self._rx = np.ascontiguousarray(rx, dtype=np.float32).reshape(-1)
        self._ry = np.ascontiguousarray(ry, dtype=np.float32).reshape(-1)
        self._row_offsets = np.arange(camera.height, dtype=np.int64) * camera.width
        self._ry_of_row = (np.arange(camera.height) - camera.cy) / camera.fy
        # Integer prefix sums of flat index * raw depth must not overflow int64.
        n_pixels = camera.width * camera.height
        self._exact_sums = n_pixels * n_pixels * 65535 < 2**62
        # Local coordinates must hold the farthest point, the depth limit along the most
        # oblique ray (an image corner, not just the optical axis), seen from any camera of
        # a group: up to ``motion_budget_vox`` voxels from the group's origin on each axis.
        range_vox = cfg.max_depth_m * float(np.sqrt(1.0 + rx**2 + ry**2).max()) \
            / cfg.voxel_size_m
        self._bits = max(2, int(np.ceil(np.log2(2 * (range_vox + 4)))))
        if (1 << (self._bits - 1)) - range_vox - 4 < min(64.0, range_vox / 4):
            self._bits += 1  # too little room left for motion: one more bit per axis
        self._local_offset = 1 << (self._bits - 1)
        self.motion_budget_vox = self._local_offset - range_vox - 4
        self._key_dtype = np.int32 if 3 * self._bits <= 31 else np.int64
        # Depth range in raw integer units, so that a uint16 image is tested with one
        # wrapping subtraction and one comparison: d - lo <= hi - lo (mod 2^16) <=> lo <= d <= hi.
        lo = max(1, int(np.ceil(round(cfg.min_depth_m / camera.depth_scale_m, 6))))
        hi = min(65535, int(np.floor(round(cfg.max_depth_m / camera.depth_scale_m, 6))))
        self._raw_lo = np.uint16(min(lo, 65535))
        self._raw_span = np.uint16(hi - lo) if hi >= lo else None

    def _valid_pixels(self, depth: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(flat indices of the in-range pixels, their depth in metres as float32, and
        their raw integer depth, or None for float images)."""
        cam, cfg = self.camera, self.cfg
        if depth.dtype == np.uint16:
            if self._raw_span is None:
                return np.empty(0, np.intp), np.empty(0, np.float32), None
            shifted = np.subtract(depth, self._raw_lo, dtype=np.uint16)
            flat_idx = np.flatnonzero(shifted.reshape(-1) <= self._raw_span)
            raw = depth.reshape(-1).take(flat_idx)
            z = raw.astype(np.float32)
            z *= np.float32(cam.depth_scale_m)
            return flat_idx, z, raw
        z = cam.depth_to_metres(depth).reshape(-1)
        flat_idx = np.flatnonzero(cam.valid_mask(z, cfg.min_depth_m, cfg.max_depth_m))
        return flat_idx, z[flat_idx], None

    def _run_starts(self, keys: np.ndarray, row_firsts: np.ndarray) -> np.ndarray:
        """Where runs of equal consecutive keys start, also cut at image rows (each row's
        first valid pixel is ``row_firsts``), so that a run's rays share one y/z: its y sum
        is that times its z sum."""
        n = keys.size
        is_start = np.empty(n, dtype=bool)
        is_start[0] = True
        np.not_equal(keys[1:], keys[:-1], out=is_start[1:])
        is_start[row_firsts[row_firsts < n]] = True
        return is_start

    def _run_sums_raw(self, raw: np.ndarray, flat_idx: np.ndarray, starts: np.ndarray,
                      M: np.ndarray) -> np.ndarray:
        """(4, runs) world-frame point sums and counts of the runs of integer depth ``raw``
        (gathered at ``flat_idx``) seen from pose ``M`` (3x4), from exact integer prefix
        sums.

        With pixel column u and row v, a point is d * scale * ((u - cx) / fx, ry(v), 1),
        so a run's world sum along axis k is a_k * sum(u d) + g_k(v) * sum(d) + t_k * n,
        with a_k = M[k, 0] scale / fx and g_k(v) one value per image row. sum(u d) =
        sum(flat index * d) - row * width * sum(d) keeps it to two prefix sums over the
        points (an integer cumsum is about 3x faster than a weighted bincount).
        """
        cam = self.camera
        d = raw.astype(np.int64)
        bounds = np.append(starts, d.size)
        prefix = np.empty(d.size + 1, dtype=np.int64)
        prefix[0] = 0
        np.cumsum(d, out=prefix[1:])
        sum_d = np.diff(prefix.take(bounds))
        d *= flat_idx
        np.cumsum(d, out=prefix[1:])
        sum_ud = np.diff(prefix.take(bounds))
        row = flat_idx.take(starts) // cam.width
        sum_ud -= row * cam.width * sum_d
        sums = np.empty((4, starts.size))
        sums[3] = np.diff(bounds)
        term = np.empty(starts.size)
        per_x = cam.depth_scale_m / cam.fx
        for k in range(3):
            out = sums[k]
            np.multiply(sum_ud, M[k, 0] * per_x, out=out)
            per_row = (M[k, 1] * self._ry_of_row + M[k, 2]) * cam.depth_scale_m \
                - M[k, 0] * cam.cx * per_x
            np.multiply(sum_d, per_row.take(row), out=term)
            out += term
            np.multiply(sums[3], M[k, 3], out=term)
            out += term
        return sums

    def _run_sums_float(self, z: np.ndarray, xc: np.ndarray, flat_idx: np.ndarray,
                        is_start: np.ndarray, starts: np.ndarray, M: np.ndarray
                        ) -> np.ndarray:
        """As :meth:`_run_sums_raw` for float depth: weighted sums per run, in the camera
        frame and then moved to the world (sum(R p + t) = R sum(p) + n t)."""
        run_sums = np.empty((4, starts.size))
        _sum_by(_group_numbers(is_start), starts.size, [xc, z], out=run_sums[0:3:2])
        np.multiply(run_sums[2], self._ry[flat_idx[starts]], out=run_sums[1])
        run_sums[3, :-1] = np.diff(starts)
        run_sums[3, -1] = z.size - starts[-1]
        cam_sums = run_sums[:3].copy()
        for k in range(3):  # row by row: no BLAS threads
            row = run_sums[k]
            np.multiply(run_sums[3], M[k, 3], out=row)
            for j in range(3):
                row += M[k, j] * cam_sums[j]
        return run_sums

    def _runs(self, depth: np.ndarray, T_world_cam: np.ndarray, origin: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, int] | None:
        """(local key of each run, its (4, runs) world-frame sums and count, points) of one
        frame, with keys relative to voxel ``origin``; None when no pixel is valid."""
        flat_idx, z, raw = self._valid_pixels(depth)
        if flat_idx.size == 0:
            return None
        rx = self._rx.take(flat_idx)
        row_firsts = np.searchsorted(flat_idx, self._row_offsets)
        row_counts = np.diff(row_firsts, append=flat_idx.size)
        M = np.asarray(T_world_cam, dtype=np.float64)[:3, :]
        s = self.cfg.voxel_size_m
        # Local voxel coordinate = (R p + t) / s - origin + offset with p = z (x/z, y/z, 1):
        # z (a x/z + d) + c on axis k, with a = (R/s)[k, 0] and d = (R/s)[k, 1] y/z +
        # (R/s)[k, 2] one value per image row (the valid pixels are in row-major order, so
        # it is a cheap repeat, not a gather). It is positive, so truncation is floor.
        A = M[:, :3] / s
        c = (M[:, 3] / s - origin + self._local_offset).astype(np.float32)
        b = self._bits
        v = np.empty_like(z)
        local = None
        for k in range(3):
            per_row = (A[k, 1] * self._ry_of_row + A[k, 2]).astype(np.float32)
            np.multiply(rx, np.float32(A[k, 0]), out=v)
            v += np.repeat(per_row, row_counts)
            v *= z
            v += c[k]
            vk = v.astype(self._key_dtype)
            if local is None:
                local = vk
            else:
                local <<= b
                local |= vk
        # Consecutive equal keys (neighbouring pixels in one voxel) are collapsed into runs
        # in linear time and summed per run; only the much shorter run list is sorted.
        is_start = self._run_starts(local, row_firsts)
        starts = np.flatnonzero(is_start)
        sums = (self._run_sums_raw(raw, flat_idx, starts, M)
                if raw is not None and self._exact_sums
                else self._run_sums_float(z, rx * z, flat_idx, is_start, starts, M))
        return local.take(starts), sums, int(flat_idx.size)

    def reduce_group(self, frames: list[tuple[np.ndarray, np.ndarray]]
                     ) -> tuple[FrameReduction, int]:
        """(one reduction of several frames' (depth, T_world_cam), how many of them had no
        valid depth). The cameras must lie within ``motion_budget_vox`` voxels of the
        first on every axis (see :func:`group_frames`)."""
        s = self.cfg.voxel_size_m
        origin = np.floor(np.asarray(frames[0][1], dtype=np.float64)[:3, 3] / s)
        parts = [self._runs(depth, T, origin) for depth, T in frames]
        parts = [p for p in parts if p is not None]
        n_empty = len(frames) - len(parts)
        if not parts:
            return _empty_reduction(), n_empty
        run_keys = np.concatenate([p[0] for p in parts]) if len(parts) > 1 else parts[0][0]
        run_sums = (np.concatenate([p[1] for p in parts], axis=1) if len(parts) > 1
                    else parts[0][1])
        keys, inverse_of_run = _unique_inverse(run_keys)
        values = _sum_by(inverse_of_run, keys.size, list(run_sums))
        # Local to global keys, one axis field at a time: global field = local field +
        # (group origin - local offset + global offset), which stays in range.
        b = self._bits
        mask = (1 << b) - 1
        shift = origin.astype(np.int64) - self._local_offset + _OFFSET
        gkeys = (keys >> (2 * b)).astype(np.int64)
        gkeys += shift[0]
        gkeys <<= _BITS
        gkeys += ((keys >> b) & mask) + shift[1]
        gkeys <<= _BITS
        gkeys += (keys & mask) + shift[2]
        # Local key order is the lexicographic (x, y, z) order, as is the global packing.
        return FrameReduction(gkeys, values, sum(p[2] for p in parts)), n_empty

    def reduce(self, depth: np.ndarray, T_world_cam: np.ndarray) -> FrameReduction:
        """One frame's reduction."""
        return self.reduce_group([(depth, T_world_cam)])[0]


@dataclass
class FusionResult:
    """A fused cloud: one point (centroid) per occupied voxel, plus bookkeeping."""

    points: np.ndarray
    """(M, 3) float64 voxel centroids, world frame, metres."""
    counts: np.ndarray
    """(M,) number of raw points that fell in each voxel."""
    voxel_size_m: float
    voxel_coords: np.ndarray | None = None
    """(M, 3) integer voxel index of each point (voxel = floor(p / voxel_size))."""
    frames_used: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    points_integrated: int = 0
    voxels_before_filter: int = 0
    seconds: float = 0.0
    peak_table_bytes: int = 0

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self.points) == 0:
            return np.zeros(3), np.zeros(3)
        from ipmap.costmap import column_bounds

        return column_bounds(self.points)

    def summary(self) -> dict:
        lo, hi = self.bounds
        return {
            "frames_used": self.frames_used,
            "frames_dropped": dict(self.dropped),
            "points_integrated": int(self.points_integrated),
            "voxels": int(len(self.points)),
            "voxels_before_filter": int(self.voxels_before_filter),
            "voxel_size_m": self.voxel_size_m,
            "bounds_min_m": [round(float(v), 4) for v in lo],
            "bounds_max_m": [round(float(v), 4) for v in hi],
            "seconds": round(self.seconds, 3),
        }


ProgressFactory = Callable[[int], "Progress"]


class Progress:
    """Minimal progress interface: ``update(n)`` and ``close()`` (tqdm satisfies it)."""

    def update(self, n: int = 1) -> None: ...

    def close(self) -> None: ...


#: Frames reduced and merged together before they meet the voxel table. Fixed, so the
#: summation order (and so every output bit) is the same for any number of workers.
CHUNK_FRAMES = 16
#: At most this many consecutive frames of a chunk share a local origin and have their runs
#: sorted together: fewer, larger reductions to merge per chunk, from sorts that still fit
#: the cache. Measured fuse/decode on the 1000-frame benchmark: 1.92 with 1 frame per group,
#: 1.71 with 2, 1.69 with 4, 1.81 with 8.
GROUP_FRAMES = 4


def group_frames(T_world_cam: np.ndarray, voxel_size_m: float, motion_budget_vox: float
                 ) -> list[tuple[int, int]]:
    """[start, stop) of each group of consecutive frames reduced together: at most
    GROUP_FRAMES, never across a chunk boundary, with every camera within
    ``motion_budget_vox`` voxels of the first one's voxel on each axis. Depends on the
    poses alone, so it is the same for any number of workers."""
    pos = np.asarray(T_world_cam, dtype=np.float64)[:, :3, 3] / voxel_size_m
    groups: list[tuple[int, int]] = []
    start, origin = 0, None
    for i in range(len(pos) + 1):
        if origin is not None and (
                i == len(pos) or i - start == GROUP_FRAMES or i % CHUNK_FRAMES == 0
                or np.abs(pos[i] - origin).max() > motion_budget_vox):
            groups.append((start, i))
            origin = None
        if origin is None and i < len(pos):
            start, origin = i, np.floor(pos[i])
    return groups


@dataclass
class ChunkReduction:
    """Consecutive frames merged into one reduction, with how many had no valid depth."""

    reduction: FrameReduction
    n_frames: int
    n_empty: int


def _merge_chunk(parts: list[tuple[FrameReduction, int, int]]) -> ChunkReduction:
    """Groups' (reduction, frames, frames without valid depth) as one chunk."""
    return ChunkReduction(merge_reductions([p[0] for p in parts]),
                          sum(p[1] for p in parts), sum(p[2] for p in parts))


def _chunk_stream(seq: Sequence, integ: FrameIntegrator, workers: int
                  ) -> Iterator[ChunkReduction]:
    """Chunks of consecutive frames, decoded, reduced and merged, in frame order, in
    worker threads (OpenCV and most numpy passes release the GIL). Folder sources run
    whole chunks per thread; bags are read in one sequential pass by their own reader
    threads and reduced group by group here.
    """
    groups = group_frames(seq.T_world_cam, integ.cfg.voxel_size_m, integ.motion_budget_vox)
    chunks: list[list[tuple[int, int]]] = []
    for g in groups:
        if not chunks or g[0] // CHUNK_FRAMES != chunks[-1][0][0] // CHUNK_FRAMES:
            chunks.append([])
        chunks[-1].append(g)

    def reduce(group: tuple[int, int], depths: list[np.ndarray]
               ) -> tuple[FrameReduction, int, int]:
        red, n_empty = integ.reduce_group(
            [(d, seq.T_world_cam[i]) for i, d in zip(range(*group), depths, strict=True)])
        return red, group[1] - group[0], n_empty

    if seq.stream_depth is not None:
        prefetch = 2 * workers + 2
        stream = seq.iter_depth(prefetch, workers)

        def batches() -> Iterator[tuple[tuple[int, int], list[np.ndarray]]]:
            for g in groups:
                depths = list(itertools.islice(stream, g[1] - g[0]))
                if len(depths) != g[1] - g[0]:
                    raise DataError(f"{seq.path}: the depth stream ended early")
                yield g, depths

        parts = ordered_map(lambda item: reduce(*item), batches(), workers,
                            max(1, prefetch // GROUP_FRAMES))
        for chunk in chunks:
            yield _merge_chunk([next(parts) for _ in chunk])
        return

    def job(chunk: list[tuple[int, int]]) -> ChunkReduction:
        return _merge_chunk([
            reduce(g, [seq.read_depth(int(seq.source_indices[i])) for i in range(*g)])
            for g in chunk])

    yield from ordered_map(job, chunks, workers, workers + 1)


def fuse(seq: Sequence, cfg: FusionConfig | None = None, progress: Progress | None = None,
         workers: int = 2) -> FusionResult:
    """Fuse every valid pixel of every frame into a voxel-centroid cloud (streaming).

    ``workers`` threads decode and reduce frames; the result does not depend on how many.
    """
    cfg = cfg or FusionConfig()
    cfg.validate()
    if cfg.tsdf:
        return fuse_tsdf(seq, cfg, progress)
    t0 = time.perf_counter()
    acc = VoxelAccumulator(cfg.voxel_size_m)
    integ = FrameIntegrator(seq.camera, cfg)
    dropped = dict(seq.dropped)
    used = 0
    peak = 0
    for chunk in _chunk_stream(seq, integ, workers):
        if chunk.n_empty:
            key = "no valid depth in range"
            dropped[key] = dropped.get(key, 0) + chunk.n_empty
        used += chunk.n_frames - chunk.n_empty
        acc.add_reduction(chunk.reduction)
        peak = max(peak, acc.nbytes())
        if progress is not None:
            progress.update(chunk.n_frames)
    pts, counts, vox = acc.centroids(cfg.min_points_per_voxel)
    n_before = len(pts)
    if cfg.outlier_nb_neighbors > 0 and len(pts) > cfg.outlier_nb_neighbors:
        keep = remove_outliers(pts, cfg.outlier_nb_neighbors, cfg.outlier_std_ratio)
        pts, counts, vox = pts[keep], counts[keep], vox[keep]
    return FusionResult(
        points=pts, counts=counts, voxel_size_m=cfg.voxel_size_m, voxel_coords=vox,
        frames_used=used,
        dropped=dropped, points_integrated=acc.points_added, voxels_before_filter=n_before,
        seconds=time.perf_counter() - t0, peak_table_bytes=peak,
    )


def remove_outliers(pts: np.ndarray, nb_neighbors: int, std_ratio: float) -> np.ndarray:
    """Indices of the points Open3D's statistical outlier removal keeps."""
    from ipmap._o3d import o3d as _load_o3d
    o3d = _load_o3d()

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, idx = pcd.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    return np.asarray(idx, dtype=np.int64)


def fuse_tsdf(seq: Sequence, cfg: FusionConfig, progress: Progress | None = None) -> FusionResult:
    """Integrate frames into an Open3D VoxelBlockGrid TSDF and extract its surface points."""
    from ipmap._o3d import o3d as _load_o3d
    o3d = _load_o3d()
    import open3d.core as o3c

    t0 = time.perf_counter()
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1,), (1,)), voxel_size=cfg.voxel_size_m, block_resolution=8,
        block_count=50_000, device=device,
    )
    K = o3c.Tensor(seq.camera.K, o3c.float64)
    dropped = dict(seq.dropped)
    used, n_points = 0, 0
    for frame in seq.frames():
        z = frame.depth_m()
        valid = seq.camera.valid_mask(z, cfg.min_depth_m, cfg.max_depth_m)
        if not valid.any():
            dropped["no valid depth in range"] = dropped.get("no valid depth in range", 0) + 1
            if progress is not None:
                progress.update(1)
            continue
        z = np.where(valid, z, 0.0).astype(np.float32)
        depth = o3d.t.geometry.Image(o3c.Tensor(z))
        extrinsic = o3c.Tensor(np.linalg.inv(frame.T_world_cam), o3c.float64)
        coords = vbg.compute_unique_block_coordinates(
            depth, K, extrinsic, depth_scale=1.0, depth_max=cfg.max_depth_m,
            trunc_voxel_multiplier=cfg.tsdf_trunc_voxels)
        vbg.integrate(coords, depth, K, extrinsic, depth_scale=1.0, depth_max=cfg.max_depth_m,
                      trunc_voxel_multiplier=cfg.tsdf_trunc_voxels)
        used += 1
        n_points += int(valid.sum())
        if progress is not None:
            progress.update(1)
    pcd = vbg.extract_point_cloud()
    pts = (pcd.point.positions.numpy().astype(np.float64) if "positions" in pcd.point
           else np.empty((0, 3)))
    # One point per voxel, as in the default mode.
    acc = VoxelAccumulator(cfg.voxel_size_m)
    if len(pts):
        vox = np.floor(pts / cfg.voxel_size_m).astype(np.int32)
        acc.add_reduction(reduce_points(vox, pts))
    pts, counts, vox = acc.centroids()
    return FusionResult(
        points=pts, counts=counts, voxel_size_m=cfg.voxel_size_m, voxel_coords=vox,
        frames_used=used,
        dropped=dropped, points_integrated=n_points, voxels_before_filter=len(pts),
        seconds=time.perf_counter() - t0,
    )


def write_ply(path, points: np.ndarray) -> None:
    """Write points as a binary PLY through Open3D, atomically (temp name, then rename)."""
    import os
    from pathlib import Path

    from ipmap._o3d import o3d as _load_o3d
    o3d = _load_o3d()

    path = Path(path)
    if len(points) == 0:
        raise DataError(f"{path}: no points to write (all depth invalid or out of range?)")
    tmp = temp_path(path, keep_suffix=True)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    ok = o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False)
    # Open3D reports a write that ran out of space as success: check the size (3 doubles
    # a point after the header) before the file takes the final name.
    if not ok or not tmp.is_file() or tmp.stat().st_size < 24 * len(points):
        tmp.unlink(missing_ok=True)
        raise DataError(f"{path}: could not write the PLY (disk full?)")
    os.replace(tmp, path)


def read_ply(path) -> np.ndarray:
    """Points (N, 3) float64 of a PLY file; a clear error when unreadable or empty."""
    from pathlib import Path

    from ipmap._o3d import o3d as _load_o3d
    o3d = _load_o3d()

    from ipmap.errors import InputError

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    with open(path, "rb") as fh:
        if fh.read(3) != b"ply":
            raise InputError(f"{path}: not a PLY file")
    pcd = o3d.io.read_point_cloud(str(path), format="ply")
    pts = np.asarray(pcd.points, dtype=np.float64)
    if len(pts) == 0:
        raise InputError(f"{path}: PLY holds no points (or could not be parsed)")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        raise InputError(f"{path}: PLY holds no points with finite coordinates")
    return pts
