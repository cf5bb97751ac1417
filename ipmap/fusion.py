"""Streaming fusion of depth frames into a voxel map.

Each frame is reduced on its own to (voxel key, point sum, point count) triples, which are
merged into one sorted table of occupied voxels. Memory therefore grows with the mapped
volume (occupied voxels), never with the number of frames or raw points.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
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
    """One frame's contribution: unique sorted voxel keys with point sums and counts."""

    keys: np.ndarray
    sums: np.ndarray
    counts: np.ndarray
    n_points: int


def _group(keys: np.ndarray, columns: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, list]:
    """Unique sorted ``keys`` with per-key counts and per-key sums of each of ``columns``.

    Consecutive equal keys (neighbouring pixels in one voxel) are collapsed into runs first,
    in linear time; only the much shorter run list is sorted (stable sort: runs are partly
    ordered, which timsort exploits). Sums use ``bincount``, one linear pass per column.
    """
    is_start = np.empty(keys.size, dtype=bool)
    is_start[0] = True
    np.not_equal(keys[1:], keys[:-1], out=is_start[1:])
    run_of_point = np.cumsum(is_start, dtype=np.int32) - 1  # int32: half the memory traffic
    run_keys = keys[is_start]
    order = np.argsort(run_keys, kind="stable")
    sorted_keys = run_keys[order]
    first = np.empty(sorted_keys.size, dtype=bool)
    first[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    uid_sorted = np.cumsum(first) - 1
    uid_of_run = np.empty(run_keys.size, dtype=np.int64)
    uid_of_run[order] = uid_sorted
    uid = uid_of_run[run_of_point]
    n_unique = int(uid_sorted[-1]) + 1
    counts = np.bincount(uid, minlength=n_unique)
    sums = [np.bincount(uid, weights=c, minlength=n_unique) for c in columns]
    return sorted_keys[first], counts, sums


def reduce_points(voxel_coords: np.ndarray, points: np.ndarray) -> FrameReduction:
    """Group (N, 3) points by their (N, 3) integer voxel coordinates (any order)."""
    n = len(points)
    if n == 0:
        return FrameReduction(np.empty(0, np.int64), np.empty((0, 3)), np.empty(0, np.int64), 0)
    keys, counts, sums = _group(pack_keys(voxel_coords), [points[:, k] for k in range(3)])
    return FrameReduction(keys, np.stack(sums, axis=1), counts, n)


class VoxelAccumulator:
    """A sorted table of occupied voxels with running point sums and counts.

    New voxels are buffered and merged in batches, so adding a frame costs a binary search
    of its (few thousand) voxels, not a rebuild of the table.
    """

    def __init__(self, voxel_size_m: float, merge_every: int = 200_000) -> None:
        self.voxel_size_m = float(voxel_size_m)
        self.keys = np.empty(0, np.int64)
        self.sums = np.empty((0, 3), np.float64)
        self.counts = np.empty(0, np.int64)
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
            pos_c = np.minimum(pos, len(self.keys) - 1)
            found = self.keys[pos_c] == red.keys
            idx = pos_c[found]
            self.sums[idx] += red.sums[found]  # keys are unique within a reduction
            self.counts[idx] += red.counts[found]
            new = ~found
            if not np.any(new):
                return
            red = FrameReduction(red.keys[new], red.sums[new], red.counts[new], 0)
        self._pending.append(red)
        self._pending_n += len(red.keys)
        if self._pending_n >= max(self.merge_every, len(self.keys) // 4):
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self.keys, *(r.keys for r in self._pending)])
        sums = np.concatenate([self.sums, *(r.sums for r in self._pending)])
        counts = np.concatenate([self.counts, *(r.counts for r in self._pending)])
        self._pending, self._pending_n = [], 0
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        first = np.flatnonzero(np.concatenate(([True], keys[1:] != keys[:-1])))
        self.keys = keys[first]
        self.sums = np.add.reduceat(sums[order], first, axis=0)
        self.counts = np.add.reduceat(counts[order], first)

    @property
    def n_voxels(self) -> int:
        self._merge()
        return len(self.keys)

    def nbytes(self) -> int:
        return self.keys.nbytes + self.sums.nbytes + self.counts.nbytes

    def centroids(self, min_points: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points (M, 3) float64, counts (M,), voxel coords (M, 3)) of voxels with at least
        ``min_points`` points."""
        self._merge()
        keep = self.counts >= min_points
        pts = self.sums[keep] / self.counts[keep, None]
        return pts, self.counts[keep], unpack_keys(self.keys[keep])


class FrameIntegrator:
    """Back-projects a frame and reduces it to voxels, with the heavy per-pixel work done
    as whole-image OpenCV passes.

    Voxel coordinates are computed relative to the camera's own voxel, where they span only
    +-max_depth/voxel, so they fit a few bits per axis (int32 keys, exact float32) whatever
    the map size; they are shifted back to global keys after the per-frame reduction.
    """

    def __init__(self, camera: Camera, cfg: FusionConfig) -> None:
        self.camera = camera
        self.cfg = cfg
        rx, ry = camera.ray_grid()
        # Camera ray (rx, ry, 1) per pixel, flattened: gathered at the valid pixels only.
        self._rx = np.ascontiguousarray(rx, dtype=np.float32).reshape(-1)
        self._ry = np.ascontiguousarray(ry, dtype=np.float32).reshape(-1)
        span = 2 * cfg.max_depth_m / cfg.voxel_size_m + 4
        self._bits = max(1, int(np.ceil(np.log2(span))))
        self._local_offset = 1 << (self._bits - 1)
        self._key_dtype = np.int32 if 3 * self._bits <= 31 else np.int64
        # Depth range in raw units, to test uint16 images before any conversion.
        self._raw_lo = cfg.min_depth_m / camera.depth_scale_m
        self._raw_hi = cfg.max_depth_m / camera.depth_scale_m

    def reduce(self, depth: np.ndarray, T_world_cam: np.ndarray) -> FrameReduction:
        cam, cfg = self.camera, self.cfg
        if depth.dtype == np.uint16:
            with np.errstate(invalid="ignore"):
                valid = (depth >= self._raw_lo) & (depth <= self._raw_hi) & (depth > 0)
            z = depth.astype(np.float32)
            z *= np.float32(cam.depth_scale_m)
        else:
            z = cam.depth_to_metres(depth)
            with np.errstate(invalid="ignore"):
                valid = (z >= cfg.min_depth_m) & (z <= cfg.max_depth_m)
        flat_idx = np.flatnonzero(valid.reshape(-1))
        if flat_idx.size == 0:
            return FrameReduction(np.empty(0, np.int64), np.empty((0, 3)),
                                  np.empty(0, np.int64), 0)
        z = z.reshape(-1)[flat_idx]
        M = np.asarray(T_world_cam, dtype=np.float64)[:3, :]
        # Only the valid pixels are touched: camera-frame x = z rx, y = z ry, then
        # world = R (x, y, z) + t, a few 1-D float32 passes per axis with no temporaries
        # the size of the image.
        xc = self._rx[flat_idx]
        xc *= z
        yc = self._ry[flat_idx]
        yc *= z
        R = M[:, :3].astype(np.float32)
        origin = np.floor(M[:, 3] / cfg.voxel_size_m)
        inv = np.float32(1.0 / cfg.voxel_size_m)
        world, vox = [], []
        tmp = np.empty_like(z)
        for k in range(3):
            w = np.multiply(xc, R[k, 0])
            w += np.multiply(yc, R[k, 1], out=tmp)
            w += np.multiply(z, R[k, 2], out=tmp)
            w += np.float32(M[k, 3])
            world.append(w)
            # Local voxel coordinate (camera voxel + offset): positive, so truncation = floor.
            v = w - np.float32(origin[k] * cfg.voxel_size_m)
            v *= inv
            v += np.float32(self._local_offset)
            vox.append(v.astype(self._key_dtype))
        b = self._bits
        local = (vox[0] << (2 * b)) | (vox[1] << b) | vox[2]
        keys, counts, sums = _group(local, world)
        mask = (1 << b) - 1
        lv = np.stack([(keys >> (2 * b)) & mask, (keys >> b) & mask, keys & mask], axis=1)
        gv = lv.astype(np.int64) + (origin.astype(np.int64) - self._local_offset)
        # Local key order is the lexicographic (x, y, z) order, as is the global packing.
        return FrameReduction(pack_keys(gv), np.stack(sums, axis=1), counts, int(flat_idx.size))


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


def _reduce_stream(seq: Sequence, integ: FrameIntegrator, workers: int,
                   prefetch: int) -> Iterable[tuple[int, FrameReduction]]:
    """Decode + reduce frames in worker threads (OpenCV and numpy release the GIL), yielding
    results in frame order with a bounded look-ahead."""
    if seq.stream_depth is not None:
        # Sequential sources (bags) decode in their own reader threads; reduce here.
        def reduce(item: tuple[int, np.ndarray]) -> tuple[int, FrameReduction]:
            i, depth = item
            return i, integ.reduce(depth, seq.T_world_cam[i])

        depths = enumerate(seq.iter_depth(prefetch, workers))
        yield from ordered_map(reduce, depths, workers, prefetch)
        return

    def job(i: int) -> tuple[int, FrameReduction]:
        depth = seq.read_depth(int(seq.source_indices[i]))
        return i, integ.reduce(depth, seq.T_world_cam[i])

    yield from ordered_map(job, range(len(seq)), workers, prefetch)


def fuse(seq: Sequence, cfg: FusionConfig | None = None, progress: Progress | None = None,
         workers: int = 2) -> FusionResult:
    """Fuse every valid pixel of every frame into a voxel-centroid cloud (streaming)."""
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
    for _, red in _reduce_stream(seq, integ, workers, prefetch=2 * workers + 2):
        if red.n_points == 0:
            dropped["no valid depth in range"] = dropped.get("no valid depth in range", 0) + 1
        else:
            acc.add_reduction(red)
            used += 1
        peak = max(peak, acc.nbytes())
        if progress is not None:
            progress.update(1)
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
        with np.errstate(invalid="ignore"):
            valid = (z >= cfg.min_depth_m) & (z <= cfg.max_depth_m)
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
    if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
        tmp.unlink(missing_ok=True)
        raise DataError(f"{path}: Open3D could not write the PLY")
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
