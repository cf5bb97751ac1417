"""Streaming fusion of depth frames into a voxel map.

Every valid pixel of every frame is back-projected and added to a hash table of occupied
voxels (point sums and counts) by two compiled passes per frame: the decoding threads group
the frame's pixels into runs that share a voxel, and one thread adds the runs to the table;
no per-point arrays are formed. The kernels are C where ipmap's install compiled them
(:mod:`ipmap.fusion._ckernels`), else numba's (:mod:`ipmap.fusion._kernels`); the two agree
bit for bit. Runs are added in frame order, so the sums, and every output bit, are the same
for any number of workers. Memory grows with the mapped volume
(occupied voxels), never with the number of frames or raw points.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ipmap import _native
from ipmap.config import FusionConfig
from ipmap.errors import DataError
from ipmap.frames import Sequence
from ipmap.geometry.bounds import column_bounds
from ipmap.geometry.camera import Camera

#: Voxel coordinates are packed into one int64 key, 21 bits per axis (+-2^20 voxels).
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def pack_keys(vox: np.ndarray) -> np.ndarray:
    """(N, 3) int voxel coordinates -> (N,) int64 keys; order is lexicographic in (x, y, z)."""
    v = vox.astype(np.int64) + _OFFSET
    return (v[:, 0] << (2 * _BITS)) | (v[:, 1] << _BITS) | v[:, 2]


#: Voxel indices the keys hold on each axis: [-KEY_REACH, KEY_REACH - 1].
KEY_REACH = _OFFSET


def check_key_range(
    lo_m: np.ndarray, hi_m: np.ndarray, voxel_size_m: float, bound: bool = False
) -> None:
    """Refuse points between ``lo_m`` and ``hi_m`` (per axis) that the 21-bit voxel keys
    cannot hold: they would wrap around and merge with voxels far away, silently.
    ``bound``: the extent is a frame's bound (its farthest depth at every image corner),
    not a point's."""
    lo = np.floor(np.asarray(lo_m, dtype=np.float64) / voxel_size_m)
    hi = np.floor(np.asarray(hi_m, dtype=np.float64) / voxel_size_m)
    # one voxel of margin: the kernels' rounding may differ from this bound's in the last bit
    bad = ~((lo >= 1 - KEY_REACH) & (hi <= KEY_REACH - 2))  # NaN fails too
    if np.any(bad):
        k = int(np.flatnonzero(bad)[0])
        reach = KEY_REACH * voxel_size_m
        far = hi_m[k] if abs(hi_m[k]) >= abs(lo_m[k]) else lo_m[k]
        what = "points may reach (at its largest depth)" if bound else "points reach"
        raise DataError(
            f"{what} {float(far):.6g} m on {'xyz'[k]}, beyond the +-{reach:.6g} m "
            f"the voxel keys hold at {voxel_size_m:g} m voxels: move the poses' origin near "
            "the recording (subtract the first pose's position, say) or use larger voxels"
        )


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pack_keys`."""
    out = np.empty((len(keys), 3), dtype=np.int64)
    out[:, 0] = (keys >> (2 * _BITS)) & _MASK
    out[:, 1] = (keys >> _BITS) & _MASK
    out[:, 2] = keys & _MASK
    return out - _OFFSET


#: ``IPMAP_KERNELS`` (all compiled kernels, see :mod:`ipmap._native`): ``auto`` (the C kernels
#: where ipmap's install built them, else numba's), ``c`` (the C kernels or an error) or
#: ``numba``. Both give the same table bit for bit.
KERNELS_ENV = _native.KERNELS_ENV
#: 0.5.0's name, for the fusion kernels alone; where set, it wins over ``IPMAP_KERNELS``.
FUSION_KERNELS_ENV = _native.FUSION_KERNELS_ENV


def _kernels():
    """The compiled kernels, loaded on first use: C (:mod:`ipmap.fusion._ckernels`, loaded in
    a millisecond) where ipmap's install built them, else numba's (0.25-0.5 s to import and
    load on the first call)."""
    from ipmap.fusion import _ckernels

    if _native.use_c(_ckernels.load, "fusion kernels", _native.fusion_kernels_env()):
        return _ckernels
    from ipmap.fusion import _kernels as _fusion_kernels

    return _fusion_kernels


class VoxelTable:
    """Occupied voxels with running point sums and counts: an open-addressing hash table
    (one record per slot: int64 key, float64 x/y/z sums and count), grown by doubling.

    ``reserve`` is how many new voxels one call may add at most (a frame's pixel count):
    the table keeps that much room, so the compiled passes never need to grow it.
    """

    #: Grow once the table would be fuller than this with a whole reserve added: linear
    #: probing stays short and memory stays within 1.2-2.4 slots per voxel.
    MAX_LOAD = 0.85

    def __init__(self, voxel_size_m: float, reserve: int = 1 << 16) -> None:
        self.voxel_size_m = float(voxel_size_m)
        self.reserve = int(reserve)
        self._k = _kernels()
        cap = 1 << 12
        while cap * self.MAX_LOAD < self.reserve:
            cap *= 2
        self._alloc(cap)
        # (voxels used, hash shift): shared with the kernels, which update the count.
        self.state = np.array([0, 64 - (cap.bit_length() - 1)], dtype=np.int64)
        self.points_added = 0

    def _alloc(self, cap: int) -> None:
        self.table = np.zeros((cap, 5), dtype=np.float64)
        self.table.view(np.int64)[:, 0] = self._k.EMPTY

    def make_room(self, new: int | None = None) -> None:
        """Grow (rehash into twice the slots) unless ``new`` voxels (default: a full
        reserve) still fit."""
        cap = self.slots
        need = self.reserve if new is None else int(new)
        if self.state[0] + need <= self.MAX_LOAD * cap:
            return
        while self.state[0] + need > self.MAX_LOAD * cap:
            cap *= 2
        old = self.table
        self._alloc(cap)
        shift = 64 - (cap.bit_length() - 1)
        self._k.rehash(old, self.table, shift)
        self.state[1] = shift

    def add_points(self, points: np.ndarray) -> None:
        """Add (N, 3) world points, any order."""
        points = np.ascontiguousarray(points, dtype=np.float64)
        if len(points):
            check_key_range(*column_bounds(points), self.voxel_size_m)
        keys = pack_keys(np.floor(points / self.voxel_size_m))
        for start in range(0, len(points), self.reserve):
            self.make_room()
            self._k.add_points(
                self.table,
                self.state,
                keys[start : start + self.reserve],
                points[start : start + self.reserve],
            )
        self.points_added += len(points)

    @property
    def slots(self) -> int:
        return len(self.table)

    @property
    def n_voxels(self) -> int:
        return int(self.state[0])

    def nbytes(self) -> int:
        return self.table.nbytes

    def centroids(
        self, min_points: int = 1, release: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points (M, 3) float64, counts (M,), voxel coords (M, 3)) of voxels with at least
        ``min_points`` points, in key order (lexicographic in voxel x, y, z). ``release``:
        empty the table as soon as it is copied out (lower peak memory)."""
        keys, vals = self._k.compact(self.table, self.n_voxels)
        if release:
            self._alloc(4096)
            self.state[:] = (0, 64 - 12)
        return self._k.gather_centroids(keys, vals, np.argsort(keys), float(min_points))


class FrameIntegrator:
    """Adds depth frames of one camera to a :class:`VoxelTable`, one compiled pass each.

    :meth:`runs` may run in any number of threads at once (each has buffers of its own);
    :meth:`add_runs` (and :meth:`integrate`, which does both) in the one thread that owns the
    table.
    """

    def __init__(self, camera: Camera, cfg: FusionConfig) -> None:
        self.camera = camera
        self.cfg = cfg
        # Depth range in raw integer units for 16-bit images (exact integer comparisons).
        lo = max(1, int(np.ceil(round(cfg.min_depth_m / camera.depth_scale_m, 6))))
        hi = min(65535, int(np.floor(round(cfg.max_depth_m / camera.depth_scale_m, 6))))
        self._raw_range = (float(lo), float(hi))
        # A quick bound for the key-range check: no point is further from the camera than
        # the depth limit times this, the length of the longest ray (an image corner's) per
        # unit of depth.
        self._ray_length = max(
            np.sqrt(((u - camera.cx) / camera.fx) ** 2 + ((v - camera.cy) / camera.fy) ** 2 + 1)
            for u in (0.0, camera.width - 1.0)
            for v in (0.0, camera.height - 1.0)
        )
        self._reach_m = (KEY_REACH - 2) * cfg.voxel_size_m
        self._k = _kernels()
        self._scratch = threading.local()
        # Run buffers (one frame's worth each) that add_runs is done with: as many exist as
        # frames are in flight between the decoding threads and add_runs.
        self._free_buffers: list[tuple[np.ndarray, np.ndarray]] = []
        self._own_buffers: list[np.ndarray] = []

    def new_table(self) -> VoxelTable:
        return VoxelTable(self.cfg.voxel_size_m, reserve=self.camera.width * self.camera.height)

    def _coefficients(self, T_world_cam: np.ndarray, scale: float) -> np.ndarray:
        """(3, 4): per world axis k, (a_k, b_k, c_k, t_k) such that the pixel (u, v) with
        value d lies at d (a_k u + b_k + c_k v) + t_k (see ``frame_runs``)."""
        cam = self.camera
        T = np.asarray(T_world_cam, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]
        coef = np.empty((3, 4))
        coef[:, 0] = R[:, 0] * scale / cam.fx
        coef[:, 1] = scale * (R[:, 2] - R[:, 0] * cam.cx / cam.fx - R[:, 1] * cam.cy / cam.fy)
        coef[:, 2] = R[:, 1] * scale / cam.fy
        coef[:, 3] = t
        return coef

    def _check_reach(self, depth: np.ndarray, coef: np.ndarray, hi: float, scale: float) -> None:
        """Refuse a frame whose points the voxel keys cannot hold (far from the origin, or
        tiny voxels). Every point lies in the pyramid from the camera to the image corners
        at the frame's largest depth (at most ``hi``, in the image's units of ``scale`` m),
        so those five points bound the frame."""
        t = coef[:, 3]
        far = hi * scale * self._ray_length
        if max(abs(t[0]), abs(t[1]), abs(t[2])) + far < self._reach_m:
            return  # the usual case, decided without looking at the image
        d_max = float(np.fmax.reduce(depth, axis=None)) if depth.size else 0.0  # NaN skipped
        if not d_max > 0:
            return  # no valid pixel (all NaN or zero)
        d = min(d_max, hi)
        h, w = depth.shape
        u = np.array([0.0, w - 1.0, 0.0, w - 1.0])
        v = np.array([0.0, 0.0, h - 1.0, h - 1.0])
        corners = d * (coef[:, :1] * u + coef[:, 1:2] + coef[:, 2:3] * v) + coef[:, 3:]
        pts = np.concatenate([corners, coef[:, 3:]], axis=1)
        check_key_range(pts.min(axis=1), pts.max(axis=1), self.cfg.voxel_size_m, bound=True)

    def _prepared(
        self, depth: np.ndarray, T_world_cam: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(depth, coefficients, valid range) of a frame, checked."""
        cam, cfg = self.camera, self.cfg
        if depth.shape != (cam.height, cam.width):
            raise DataError(
                f"depth image is {depth.shape[1]}x{depth.shape[0]} but the "
                f"camera is {cam.width}x{cam.height}"
            )
        if depth.dtype == np.uint16:
            lo, hi = self._raw_range
            scale = cam.depth_scale_m
        else:
            # Float (32FC1) and other images in metres; NaN (invalid) fails the range test.
            depth = cam.depth_to_metres(depth)
            lo, hi, scale = cfg.min_depth_m, cfg.max_depth_m, 1.0
        coef = self._coefficients(T_world_cam, scale)
        self._check_reach(depth, coef, hi, scale)
        return np.ascontiguousarray(depth), coef, lo, hi

    def integrate(self, table: VoxelTable, depth: np.ndarray, T_world_cam: np.ndarray) -> int:
        """Add one frame's valid pixels; returns how many were added (:meth:`runs`, then
        :meth:`add_runs`, in this thread)."""
        return self.add_runs(table, self.runs(depth, T_world_cam))

    def runs(self, depth: np.ndarray, T_world_cam: np.ndarray) -> FrameRuns:
        """The first half of :meth:`integrate`, safe in any thread (the decoding threads run
        it): the frame's runs of pixels that share a voxel, with their point sums, ready for
        :meth:`add_runs` (see :func:`ipmap.fusion._kernels.frame_runs`)."""
        depth, coef, lo, hi = self._prepared(depth, T_world_cam)
        rows = getattr(self._scratch, "rows", None)
        if rows is None:  # this thread's row scratch (4 values per column)
            rows = self._scratch.rows = np.empty(4 * self.camera.width, np.int64)
        try:  # a buffer pair add_runs has finished with (no copy, no fresh pages per frame)
            keys, vals = self._free_buffers.pop()
        except IndexError:
            n = self.camera.width * self.camera.height
            keys, vals = np.empty(n, np.int64), np.empty((n, 4), np.float64)
            self._own_buffers.append(keys)  # only these are ever reused
        n_runs, n_pixels = self._k.frame_runs(
            depth, coef, self.cfg.voxel_size_m, lo, hi, rows, keys, vals
        )
        return FrameRuns(keys[:n_runs], vals[:n_runs], n_pixels, (keys, vals))

    def add_runs(self, table: VoxelTable, runs: FrameRuns) -> int:
        """Add a frame's runs to the table (in the thread that owns it); returns the pixels
        added."""
        if runs.keys is None:
            raise ValueError("these runs were added to a table already")
        table.make_room(len(runs.keys))
        table._k.add_runs(table.table, table.state, runs.keys, runs.vals)
        table.points_added += runs.pixels
        buffers = runs.buffers
        runs.keys = runs.vals = runs.buffers = None  # type: ignore[assignment]
        # for the next frame's runs (list.append is atomic), if this integrator made them
        if buffers is not None and any(buffers[0] is b for b in self._own_buffers):
            self._free_buffers.append(buffers)
        return runs.pixels


@dataclass
class FrameRuns:
    """One frame's pixels, grouped in runs along image rows that fall in one voxel (see
    :meth:`FrameIntegrator.runs`)."""

    keys: np.ndarray
    """(R,) packed voxel key of each run."""
    vals: np.ndarray
    """(R, 4) the run's x, y, z point sums (world frame, metres) and its pixel count."""
    pixels: int
    """Valid pixels in all runs."""
    buffers: tuple[np.ndarray, np.ndarray] | None = None
    """The integrator's buffers the runs lie in, handed back by :meth:`FrameIntegrator.add_runs`."""


@dataclass
class FusionResult:
    """A fused cloud: one point (centroid) per occupied voxel, plus bookkeeping."""

    points: np.ndarray
    """(M, 3) float64 voxel centroids, world frame, metres."""
    counts: np.ndarray | None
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
    tsdf: bool = False
    """The points are a TSDF's extracted surface (one per voxel), not voxel centroids."""

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self.points) == 0:
            return np.zeros(3), np.zeros(3)

        return column_bounds(self.points)

    def summary(self) -> dict:
        lo, hi = self.bounds
        if self.tsdf:
            cloud = {"surface_points": int(len(self.points))}
        else:
            cloud = {
                "voxels": int(len(self.points)),
                "voxels_before_filter": int(self.voxels_before_filter),
            }
        return {
            "frames_used": self.frames_used,
            "frames_dropped": dict(self.dropped),
            "points_integrated": int(self.points_integrated),
            **cloud,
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


def fuse(
    seq: Sequence,
    cfg: FusionConfig | None = None,
    progress: Progress | None = None,
    workers: int = 2,
) -> FusionResult:
    """Fuse every valid pixel of every frame into a voxel-centroid cloud (streaming).

    ``workers`` threads (this one included) each decode a frame and group its pixels into
    runs, then add to the voxel table whatever frames are ready next in frame order (see
    :class:`_OrderedAdds`); the compiled passes release the GIL. The result does not depend on
    how many workers there are.
    """
    cfg = cfg or FusionConfig()
    cfg.validate()
    if cfg.tsdf:
        return fuse_tsdf(seq, cfg, progress)
    t0 = time.perf_counter()
    integ = FrameIntegrator(seq.camera, cfg)

    def frame_runs(i: int, depth: np.ndarray) -> FrameRuns:
        try:
            return integ.runs(depth, seq.T_world_cam[i])
        except DataError as exc:
            raise DataError(f"{seq.path}: frame {i}: {exc}") from None

    adds = _OrderedAdds(integ, progress)
    if seq.stream_depth is not None or workers <= 1:
        # a stream decodes in its own order (a bag's messages): this thread adds its frames
        frames = seq.iter_depth(prefetch=2 * workers + 2, workers=workers, then=frame_runs)
        n_frames = 0
        for n_frames, runs in enumerate(frames, 1):
            adds.deliver(n_frames - 1, runs)
        if n_frames != len(seq):
            raise DataError(f"{seq.path}: the depth stream ended early")
    else:
        indices = seq.source_indices

        def read(i: int) -> FrameRuns:
            return frame_runs(i, seq.read_depth(int(indices[i])))

        adds.run(read, len(seq), workers)
    table = adds.table
    dropped = dict(seq.dropped)
    if adds.empty:
        dropped["no valid depth in range"] = dropped.get("no valid depth in range", 0) + adds.empty
    pts, counts, vox = table.centroids(cfg.min_points_per_voxel, release=True)
    n_before = len(pts)
    if cfg.outlier_nb_neighbors > 0 and len(pts) > cfg.outlier_nb_neighbors:
        keep = remove_outliers(pts, cfg.outlier_nb_neighbors, cfg.outlier_std_ratio)
        pts, counts, vox = pts[keep], counts[keep], vox[keep]
    return FusionResult(
        points=pts,
        counts=counts,
        voxel_coords=vox,
        voxel_size_m=cfg.voxel_size_m,
        frames_used=adds.used,
        dropped=dropped,
        points_integrated=table.points_added,
        voxels_before_filter=n_before,
        seconds=time.perf_counter() - t0,
        peak_table_bytes=adds.peak,
    )


class _OrderedAdds:
    """Frames' runs added to one voxel table in frame order, by whichever thread is free.

    With a table thread of its own, the table's look-ups waited for a core while two
    decoding threads held both (three threads on two cores): it got about half of one, and
    fusion took 0.55 s where this takes 0.45 (300 frames, two cores). Here each of the
    ``workers`` threads takes the next frame, decodes it, groups its runs, and hands them in;
    the thread that hands in the next frame to add adds it, and any later frames that are
    already waiting, while the others go on decoding. At most ``in_flight`` frames are
    decoded and not yet added (bounded memory). The order of the adds, and so every bit of
    the table, is that of the frames, whatever the threads do.
    """

    def __init__(self, integ: FrameIntegrator, progress: Progress | None, in_flight: int = 8):
        self.integ, self.progress = integ, progress
        self.table = integ.new_table()
        self.used = self.empty = self.peak = 0
        self._lock = threading.Lock()
        self._ready: dict[int, FrameRuns] = {}
        self._next_add = 0
        self._adding = False
        self._next_frame = 0
        self._room = threading.Semaphore(in_flight)
        self._failed: list[tuple[int, BaseException]] = []
        self._workers = 1

    def deliver(self, i: int, runs: FrameRuns) -> None:
        """Hand in frame i's runs; adds them (and those after them that are waiting) if they
        are next and no other thread is adding."""
        with self._lock:
            self._ready[i] = runs
            if self._adding:
                return
            self._adding = True
        while True:
            with self._lock:
                ready = self._ready.pop(self._next_add, None)
                if ready is None or self._failed:
                    self._adding = False
                    return
                self._next_add += 1
            try:
                self._add(ready)
            except BaseException:
                with self._lock:
                    self._adding = False
                raise
            finally:
                self._room.release()

    def _add(self, runs: FrameRuns) -> None:
        if self.integ.add_runs(self.table, runs):
            self.used += 1
        else:
            self.empty += 1
        self.peak = max(self.peak, self.table.nbytes())
        if self.progress is not None:
            self.progress.update(1)

    def run(self, read: Callable[[int], FrameRuns], n: int, workers: int) -> None:
        """Frames 0..n-1, ``read(i)`` giving frame i's runs, on ``workers`` threads (this one
        and workers - 1 more). The first failing frame's error is raised."""
        self._workers = workers  # before any thread can fail and let the others go
        threads = [threading.Thread(target=self._work, args=(read, n)) for _ in range(workers - 1)]
        for t in threads:
            t.start()
        try:
            self._work(read, n)
        except BaseException as exc:  # KeyboardInterrupt, say: the others stop too
            self._fail(-1, exc)
            raise
        finally:
            for t in threads:
                t.join()
        if self._failed:
            raise min(self._failed, key=lambda f: f[0])[1]
        if self._next_add != n:  # never: every frame was handed in
            raise RuntimeError(f"fusion added {self._next_add} of {n} frames")

    def _work(self, read: Callable[[int], FrameRuns], n: int) -> None:
        while True:
            self._room.acquire()
            with self._lock:
                i = self._next_frame
                self._next_frame += 1
                stop = i >= n or bool(self._failed)
            if stop:
                self._room.release()
                return
            try:
                self.deliver(i, read(i))
            except Exception as exc:  # noqa: BLE001 - handed to the calling thread
                self._fail(i, exc)
                return

    def _fail(self, i: int, exc: BaseException) -> None:
        """Record frame i's error; no frame is added after it, and threads waiting for room
        are let go (the frames holding it will never be added)."""
        with self._lock:
            self._failed.append((i, exc))
        self._room.release(self._workers)


def remove_outliers(
    pts: np.ndarray, nb_neighbors: int, std_ratio: float, chunk: int = 16_384
) -> np.ndarray:
    """Indices (increasing) of the points Open3D's statistical outlier removal keeps: those
    whose mean distance to their ``nb_neighbors`` nearest points (the point itself among
    them) is positive and below the mean of those distances plus ``std_ratio`` sample
    standard deviations. An exact grid search in C (or scipy's k-d tree where the C kernels
    are not used; the same distances), a chunk of points at a time (bounded
    memory), instead of importing Open3D for it."""
    pts = np.asarray(pts, dtype=np.float64)
    k = min(int(nb_neighbors), len(pts))
    if k <= 0:
        return np.arange(len(pts))
    avg = None
    from ipmap.fusion import _ckernels

    if _kernels() is _ckernels:
        # exact k nearest on a grid, in C: the same distances as the k-d tree's, without
        # importing scipy.spatial (0.07 s, about as long as the query itself)
        avg = _ckernels.knn_mean_distances(pts, k, chunk)
    if avg is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(pts)
        avg = np.empty(len(pts))
        for start in range(0, len(pts), chunk):
            dist, _ = tree.query(pts[start : start + chunk], k=k, workers=-1)
            avg[start : start + chunk] = dist.reshape(len(dist), -1).mean(axis=1)
    valid = avg > 0
    n_valid = int(valid.sum())
    if n_valid == 0:
        return np.empty(0, np.int64)
    mean = avg[valid].sum() / n_valid
    std = np.sqrt(((avg[valid] - mean) ** 2).sum() / (n_valid - 1)) if n_valid > 1 else 0.0
    return np.flatnonzero(valid & (avg < mean + std_ratio * std))


def voxel_down_sample(pts: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Open3D's ``voxel_down_sample``: the mean of the points in each voxel of a grid whose
    corner is half a voxel below the cloud's minimum (same sums in the same order, so the
    same means), in voxel order rather than Open3D's hash order."""
    pts = np.asarray(pts, dtype=np.float64)
    if len(pts) == 0:
        return pts.reshape(0, 3)
    lo = pts.min(axis=0) - voxel_size_m * 0.5
    vox = np.floor((pts - lo) / voxel_size_m).astype(np.int64)
    _, inverse, counts = np.unique(pack_keys(vox), return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.stack(
        [np.bincount(inverse, weights=pts[:, k], minlength=len(counts)) for k in range(3)], axis=1
    )
    return sums / counts[:, None]


def fuse_tsdf(seq: Sequence, cfg: FusionConfig, progress: Progress | None = None) -> FusionResult:
    """Integrate frames into an Open3D VoxelBlockGrid TSDF and extract its surface points."""
    from ipmap._o3d import o3d as _load_o3d

    o3d = _load_o3d()
    import open3d.core as o3c

    t0 = time.perf_counter()
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1,), (1,)),
        voxel_size=cfg.voxel_size_m,
        block_resolution=8,
        block_count=50_000,
        device=device,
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
            depth,
            K,
            extrinsic,
            depth_scale=1.0,
            depth_max=cfg.max_depth_m,
            trunc_voxel_multiplier=cfg.tsdf_trunc_voxels,
        )
        vbg.integrate(
            coords,
            depth,
            K,
            extrinsic,
            depth_scale=1.0,
            depth_max=cfg.max_depth_m,
            trunc_voxel_multiplier=cfg.tsdf_trunc_voxels,
        )
        used += 1
        n_points += int(valid.sum())
        if progress is not None:
            progress.update(1)
    pcd = vbg.extract_point_cloud()
    pts = (
        pcd.point.positions.numpy().astype(np.float64)
        if "positions" in pcd.point
        else np.empty((0, 3))
    )
    # One point per voxel, as in the default mode.
    table = VoxelTable(cfg.voxel_size_m)
    try:
        table.add_points(pts)
    except DataError as exc:
        raise DataError(f"{seq.path}: the TSDF's surface: {exc}") from None
    pts, counts, vox = table.centroids()
    return FusionResult(
        points=pts,
        counts=counts,
        voxel_size_m=cfg.voxel_size_m,
        voxel_coords=vox,
        frames_used=used,
        dropped=dropped,
        points_integrated=n_points,
        voxels_before_filter=len(pts),
        seconds=time.perf_counter() - t0,
        tsdf=True,
    )
