"""The C fusion kernels against their numba twins: the same voxel table, bit for bit."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from ipmap.config import FusionConfig, SourceConfig
from ipmap.errors import ConfigError
from ipmap.fusion import _ckernels as C
from ipmap.fusion import _kernels as N
from ipmap.fusion.voxels import (
    FUSION_KERNELS_ENV,
    KERNELS_ENV,
    FrameIntegrator,
    VoxelTable,
    fuse,
    pack_keys,
)
from ipmap.sources import open_source
from tests.support import shared

if not C.load():
    if os.environ.get("CI"):
        pytest.fail("the C fusion kernels were not built (is there a C compiler?)")
    pytest.skip("the C fusion kernels were not built (no C compiler)", allow_module_level=True)


def _fresh(cap: int = 1 << 16) -> tuple[np.ndarray, np.ndarray]:
    table = np.zeros((cap, 5))
    table.view(np.int64)[:, 0] = N.EMPTY
    return table, np.array([0, 64 - (cap.bit_length() - 1)], np.int64)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    # as integers: the free slots' keys (-1) are NaN as doubles
    return a.shape == b.shape and np.array_equal(a.view(np.int64), b.view(np.int64))


def _frames(seq, n):
    integ = FrameIntegrator(seq.camera, FusionConfig(voxel_size_m=0.04))
    for i in range(min(n, len(seq))):
        depth = seq.read_depth(int(seq.source_indices[i]))
        yield integ, depth, integ._coefficients(seq.T_world_cam[i], seq.camera.depth_scale_m)


def _runs(k, depth, coef, s, lo, hi):
    n = depth.size
    rows, keys, vals = np.empty(4096, np.int64), np.empty(n, np.int64), np.empty((n, 4))
    n_runs, pixels = k.frame_runs(depth, coef, s, lo, hi, rows, keys, vals)
    return keys[:n_runs].copy(), vals[:n_runs].copy(), pixels


@pytest.mark.parametrize("scene", ["3dmatch", "demo", "demo-float"])
def test_runs_and_tables_are_bit_identical(scene, demo_scene):
    """fuse()'s two passes (runs in the decoding threads, look-ups in the table's thread):
    the same runs and the same table in C and numba."""
    seq = open_source(shared("3dmatch") if scene == "3dmatch" else demo_scene)
    tables = {k: _fresh(1 << 21) for k in (C, N)}
    for integ, depth, coef in _frames(seq, 6):
        lo, hi, s = *integ._raw_range, integ.cfg.voxel_size_m
        if scene == "demo-float":  # 32FC1 images in metres, with NaN holes
            depth = depth.astype(np.float32) * np.float32(seq.camera.depth_scale_m)
            depth[::7, ::5] = np.nan
            lo, hi = integ.cfg.min_depth_m, integ.cfg.max_depth_m
            coef = integ._coefficients(seq.T_world_cam[0], 1.0)
        runs = {k: _runs(k, depth, coef, s, lo, hi) for k in (C, N)}
        assert runs[C][2] == runs[N][2] > 0 and 0 < len(runs[C][0]) <= runs[C][2]
        assert np.array_equal(runs[C][0], runs[N][0])
        assert _same(runs[C][1], runs[N][1])
        assert runs[C][1][:, 3].sum() == runs[C][2]  # every valid pixel in one run
        for k in (C, N):
            k.add_runs(*tables[k], *runs[k][:2])
    assert _same(tables[C][0], tables[N][0])
    assert np.array_equal(tables[C][1], tables[N][1])


@pytest.mark.parametrize("voxel", [0.05, 0.045, 0.1])
@pytest.mark.parametrize("shape", [(256, 256), (257, 255)])
@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
def test_runs_on_voxel_faces_are_the_divisions(voxel, shape, dtype):
    """The C kernel multiplies by 1/s where the numba one divides by s (four pixels at a
    time where the CPU has AVX2, the rest of a row one at a time), and recomputes a row with
    the division where a coordinate lies within 1e-6 voxel of a face. Here every depth
    value's x coordinate lies just below a face, where the product and the quotient round
    to different voxels for thousands of them: the runs must still be the division's, in
    rows whose width is a multiple of four and in rows that end in a remainder."""
    off = float(1 << 20)
    depth = np.arange(shape[0] * shape[1]).reshape(shape).astype(dtype)
    # x = d * s - s * 1.01 * 2^-33: just below x / s = d, by about half a unit in the last
    # place of d + 2^20; y and z are mid-voxel
    coef = np.array(
        [
            [0.0, voxel, 0.0, -voxel * 1.01 * 2.0**-33],
            [0.0] * 3 + [0.3 * voxel],
            [0.0] * 3 + [0.6 * voxel],
        ]
    )
    x = depth.astype(np.float64) * coef[0, 1] + coef[0, 3]
    assert (np.floor(x / voxel + off) != np.floor(x * (1.0 / voxel) + off)).sum() > 1000
    runs = {k: _runs(k, depth, coef, voxel, 1.0, 65535.0) for k in (C, N)}
    assert np.array_equal(runs[C][0], runs[N][0])
    assert _same(runs[C][1], runs[N][1])
    assert runs[C][2] == runs[N][2] == depth.size - 1  # all but depth 0


def test_run_kernels_refuse_bad_arguments():
    table, state = _fresh(1 << 12)
    rows, coef = np.empty(16, np.int64), np.zeros((3, 4))
    keys, vals = np.empty(16, np.int64), np.empty((16, 4))
    depth = np.zeros((4, 4), np.uint16)
    with pytest.raises(TypeError, match="uint16 or float32"):
        C.frame_runs(depth.astype(np.int32), coef, 0.1, 1, 9, rows, keys, vals)
    with pytest.raises(ValueError, match="room for a run per pixel"):
        C.frame_runs(depth, coef, 0.1, 1, 9, rows, keys[:15], vals)
    with pytest.raises(ValueError, match="4 values per image column"):
        C.frame_runs(depth, coef, 0.1, 1, 9, rows[:15], keys, vals)
    with pytest.raises(ValueError, match="read-only"):
        C.frame_runs(depth, coef, 0.1, 1, 9, rows, keys, _frozen(vals))
    with pytest.raises(ValueError, match="voxel size"):
        C.frame_runs(depth, coef, 0.0, 1, 9, rows, keys, vals)
    with pytest.raises(ValueError, match="negative key"):
        C.add_runs(table, state, np.array([-1], np.int64), np.zeros((1, 4)))
    with pytest.raises(ValueError, match="one row per key"):
        C.add_runs(table, state, np.array([1], np.int64), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="no room"):
        C.add_runs(table, state, np.arange(5000, dtype=np.int64), np.zeros((5000, 4)))


def test_table_operations_are_bit_identical():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-3, 3, size=(20_000, 3))
    keys = pack_keys(np.floor(pts / 0.1))
    out = {}
    for k in (C, N):
        table, state = _fresh()
        k.add_points(table, state, keys, pts)
        k.add_points(table, state, keys[::3].copy(), pts[::3].copy())
        big, shift = _fresh(1 << 17)[0], 64 - 17
        k.rehash(table, big, shift)
        ck, cv = k.compact(big, int(state[0]))
        order = np.argsort(ck)
        out[k] = (big, state, ck, cv, *k.gather_centroids(ck, cv, order, 2.0))
    for a, b in zip(out[C], out[N], strict=True):
        assert _same(a, b) if a.dtype == np.float64 else np.array_equal(a, b)
    _, counts = np.unique(np.concatenate([keys, keys[::3]]), return_counts=True)
    assert len(out[C][4]) == np.count_nonzero(counts >= 2)  # the voxels holding two points


def test_fuse_gives_the_same_cloud_either_way(demo_scene, monkeypatch):
    seq = open_source(demo_scene, SourceConfig(max_frames=10))
    got = {}
    for choice in ("c", "numba"):
        monkeypatch.setenv(KERNELS_ENV, choice)
        res = fuse(seq, FusionConfig(voxel_size_m=0.05))
        got[choice] = (res.points, res.counts, res.voxel_coords, res.points_integrated)
    for a, b in zip(got["c"], got["numba"], strict=True):
        assert np.array_equal(a, b)
    monkeypatch.setenv(KERNELS_ENV, "auto")
    assert VoxelTable(0.05)._k is C


def test_kernel_choice_is_checked(monkeypatch):
    monkeypatch.setenv(KERNELS_ENV, "fortran")
    with pytest.raises(ConfigError, match="IPMAP_KERNELS='fortran'"):
        VoxelTable(0.05)
    # 0.5.0's variable still picks the fusion kernels, over IPMAP_KERNELS
    monkeypatch.setenv(FUSION_KERNELS_ENV, "numba")
    assert VoxelTable(0.05)._k is N
    monkeypatch.setenv(FUSION_KERNELS_ENV, "fortran")
    with pytest.raises(ConfigError, match="IPMAP_FUSION_KERNELS='fortran'"):
        VoxelTable(0.05)


def test_bad_arguments_never_reach_c():
    table, state = _fresh(1 << 12)
    rows = np.empty(16, np.int64)
    coef = np.zeros((3, 4))
    keys, vals = np.empty(64 * 64, np.int64), np.empty((64 * 64, 4))
    with pytest.raises(TypeError, match="C-contiguous"):
        C.frame_runs(np.zeros((4, 8), np.uint16)[:, ::2], coef, 0.1, 1, 9, rows, keys, vals)
    with pytest.raises(ValueError, match="4 values per image column"):
        C.frame_runs(np.zeros((64, 64), np.uint16), coef, 0.1, 1, 9, rows, keys, vals)
    with pytest.raises(ValueError, match="no room"):  # a full table would probe forever
        C.add_runs(table, state, np.arange(4096, dtype=np.int64), np.zeros((4096, 4)))
    with pytest.raises(ValueError, match="power of two"):
        C.compact(np.zeros((3000, 5)), 0)
    with pytest.raises(ValueError, match="must match the table"):
        C.add_points(table, np.array([0, 40], np.int64), np.zeros(1, np.int64), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="number of used slots"):
        C.compact(table, 5)
    full, _ = _fresh(1 << 12)
    full.view(np.int64)[:, 0] = 7
    with pytest.raises(ValueError, match="must be empty"):
        C.rehash(table, full, 64 - 12)


def test_fusion_alone_never_imports_numba(demo_scene):
    """What the C kernels are for: ``ipmap fuse`` starts without numba's 0.25-0.5 s."""
    code = (
        "import sys; from ipmap.fusion.cloud import fuse_source;"
        f"fuse_source({str(demo_scene)!r}, None);"
        "print('numba' in sys.modules)"
    )
    env = {**os.environ, KERNELS_ENV: "auto"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    assert out.stdout.strip() == "False"


def test_numba_runs_where_the_library_was_not_built(monkeypatch):
    monkeypatch.setattr(C, "load", lambda: False)
    monkeypatch.setenv(KERNELS_ENV, "auto")
    assert VoxelTable(0.05)._k is N
    monkeypatch.setenv(KERNELS_ENV, "c")
    with pytest.raises(ConfigError, match="were not built"):
        VoxelTable(0.05)


def _frozen(a: np.ndarray) -> np.ndarray:
    b = a.copy()
    b.flags.writeable = False
    return b


def test_corrupt_or_read_only_tables_raise_instead_of_crashing():
    """Found by probing: each of these segfaulted, hung or wrote into read-only memory."""
    rows = np.empty(64, np.int64)
    coef = np.zeros((3, 4))
    depth = np.zeros((4, 4), np.uint16)
    dup = np.zeros((4096, 5))  # every slot holds key 0: a key twice
    with pytest.raises(ValueError, match="key twice"):
        C.rehash(dup, _fresh(1 << 13)[0], 64 - 13)
    table, state = _fresh(1 << 12)
    one, val = np.array([1], np.int64), np.zeros((1, 4))
    keys, vals = np.empty(16, np.int64), np.empty((16, 4))
    with pytest.raises(ValueError, match="read-only"):
        C.add_runs(_frozen(table), state, one, val)
    with pytest.raises(ValueError, match="read-only"):
        C.frame_runs(depth, coef, 0.1, 1, 9, _frozen(rows), keys, vals)
    with pytest.raises(ValueError, match="out of range"):
        C.add_runs(table, np.array([-(10**9), 52]), one, val)
    full = np.zeros((4096, 5))
    full.view(np.int64)[:, 0] = np.arange(10, 4106)  # no free slot, although state says 0
    with pytest.raises(ValueError, match="no free slot"):
        C.add_runs(full, state, one, val)
    with pytest.raises(ValueError, match="no free slot"):
        C.add_points(full, state, np.array([1], np.int64), np.zeros((1, 3)))
    for bad_s in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="voxel size"):
            C.frame_runs(depth, coef, bad_s, 1, 9, rows, keys, vals)
    with pytest.raises(ValueError, match="finite"):
        C.frame_runs(depth, np.full((3, 4), np.nan), 0.1, 1, 9, rows, keys, vals)


def test_found_by_probing_foreign_or_spent_runs_and_bad_shifts_are_refused(demo_scene):
    """Found by a hostile probe: add_runs recycled buffers it had not made (the numba pass
    then wrote past their end), a spent FrameRuns failed obscurely, and rehash took a shift
    of 64 (undefined in C)."""
    from ipmap.fusion.voxels import FrameRuns

    seq = open_source(demo_scene)
    integ = FrameIntegrator(seq.camera, FusionConfig(voxel_size_m=0.05))
    table = integ.new_table()
    small = (np.empty(16, np.int64), np.empty((16, 4)))
    integ.add_runs(table, FrameRuns(small[0][:0], small[1][:0], 0, small))
    assert not integ._free_buffers  # not ours: never reused
    runs = integ.runs(seq.read_depth(0), seq.T_world_cam[0])
    assert integ.add_runs(table, runs) > 0
    assert len(integ._free_buffers) == 1  # ours, for the next frame
    with pytest.raises(ValueError, match="added to a table already"):
        integ.add_runs(table, runs)
    t = np.zeros((1, 5))
    t.view(np.int64)[0, 0] = 12345
    new = np.zeros((1, 5))
    new.view(np.int64)[:, 0] = -1
    with pytest.raises(ValueError, match="new_shift"):
        C.rehash(t, new, 64)
    with pytest.raises(ValueError, match="1-D"):
        keys, vals = np.zeros(2, np.int64), np.zeros((2, 4))
        C.gather_centroids(keys, vals, np.zeros((1, 2), np.int64), 1.0)


def _kd_mean_distances(pts: np.ndarray, k: int) -> np.ndarray:
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(pts).query(pts, k=k)
    return dist.reshape(len(pts), -1).mean(axis=1)  # as remove_outliers does


@pytest.mark.parametrize(
    "case",
    [
        "3dmatch",
        "plane+outliers",
        "plane+outliers, k-d tree",
        "duplicates",
        "one spot",
        "line",
        "tiny",
    ],
)
def test_grid_knn_gives_the_k_d_trees_distances_bit_for_bit(case, monkeypatch):
    """The statistical outlier filter's k nearest neighbours, found on a grid in C (no
    scipy.spatial import): the same mean distances as scipy's cKDTree, so the same points
    kept. Points beyond the grid's rings are compared with every point (knn_brute), or, when
    there are too many of them for that, given to the k-d tree."""
    rng = np.random.default_rng(5)
    if case.endswith("k-d tree"):
        monkeypatch.setattr(C, "KNN_BRUTE_PAIRS", 0)
        case = case.split(",")[0]
    if case == "3dmatch":
        seq = open_source(shared("3dmatch"), SourceConfig(max_frames=10))
        pts = fuse(seq, FusionConfig(voxel_size_m=0.03)).points
    elif case == "plane+outliers":  # outliers beyond the grid search's rings: the k-d tree
        plane = np.c_[rng.uniform(0, 10, (20_000, 2)), np.zeros(20_000)]
        pts = np.vstack([plane, rng.uniform(-50, 50, (200, 3))])
    elif case == "duplicates":
        pts = np.repeat(rng.normal(size=(300, 3)), 7, axis=0)
    elif case == "one spot":  # 6000 copies in one cell: more candidates than the first buffer
        pts = np.vstack([np.zeros((6000, 3)), rng.normal(size=(500, 3))])
    elif case == "line":
        pts = np.c_[np.linspace(0, 100, 5000), np.zeros(5000), np.zeros(5000)]
    else:
        pts = rng.normal(size=(60, 3))
    for k in (1, 8, 50):
        got = C.knn_mean_distances(pts, k, chunk=4096)
        assert got is not None
        assert np.array_equal(got, _kd_mean_distances(pts, k)), (case, k)


def test_no_piece_runs_once_run_pieces_is_interrupted():
    """Found by a probe: Ctrl-C while a thread pool started a thread left a thread running C
    on the caller's freed arrays (a segfault). run_pieces' helpers are started once per
    process, and an interrupted call returns only when no piece of it runs any more."""
    import threading

    from ipmap import _native

    if _native.worker_count() < 2:
        pytest.skip("one CPU: no helper threads")
    lock = threading.Lock()
    running, seen = [0], []

    def piece(a: int, b: int) -> int:
        with lock:
            running[0] += 1
        try:
            if threading.current_thread() is threading.main_thread():
                raise KeyboardInterrupt  # as a Ctrl-C arriving after the caller's piece
            return b - a
        finally:
            with lock:
                running[0] -= 1
                seen.append(a)

    for _ in range(50):
        with pytest.raises(KeyboardInterrupt):
            _native.run_pieces(piece, _native.pieces(0, 64, parallel=True))
        with lock:
            assert running[0] == 0
    assert _native.run_pieces(lambda a, b: b - a, _native.pieces(0, 64, True)) == [
        b - a for a, b in _native.pieces(0, 64, True)
    ]


def test_isolated_points_are_compared_with_every_point():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(8)
    pts = np.vstack([rng.normal(size=(3000, 3)), rng.uniform(-500, 500, (40, 3)), [[0, 0, 0]]])
    queries = np.array([0, 3000, 3039, 3040, 3040])
    for k in (1, 8, 50):
        d, _ = cKDTree(pts).query(pts[queries], k=k)
        assert np.array_equal(C.knn_brute(pts, k, queries), d.reshape(len(queries), -1))
    with pytest.raises(ValueError, match="queries"):
        C.knn_brute(pts, 3, np.array([len(pts)]))
    with pytest.raises(ValueError, match="k:"):
        C.knn_brute(pts, 0, queries)
    assert C.knn_brute(pts, 2, np.array([], np.int64)).shape == (0, 2)


def test_outlier_filter_with_isolated_points_never_imports_scipy_spatial():
    """Importing scipy.spatial costs 0.07 s of every map build: the few points far from the
    rest that the grid search leaves are answered in C too."""
    code = (
        "import sys, numpy as np; from ipmap.fusion.voxels import remove_outliers;"
        "rng = np.random.default_rng(5);"
        "plane = np.c_[rng.uniform(0, 10, (20000, 2)), np.zeros(20000)];"
        "pts = np.vstack([plane, rng.uniform(-50, 50, (200, 3))]);"
        "keep = remove_outliers(pts, 50, 2.0);"
        "print(len(keep) < len(pts), 'scipy.spatial' in sys.modules)"
    )
    env = {**os.environ, KERNELS_ENV: "auto"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["True", "False"]


def test_outlier_removal_keeps_the_same_points_either_way(monkeypatch):
    from ipmap.fusion import voxels

    rng = np.random.default_rng(6)
    pts = np.vstack([rng.normal(size=(5000, 3)), rng.uniform(-30, 30, (50, 3))])
    monkeypatch.setenv(KERNELS_ENV, "c")
    kept_c = voxels.remove_outliers(pts, 20, 2.0)
    monkeypatch.setenv(KERNELS_ENV, "numba")
    kept_kd = voxels.remove_outliers(pts, 20, 2.0)
    assert np.array_equal(kept_c, kept_kd) and 4900 < len(kept_c) < 5050
    # no grid for non-finite input: the k-d tree's answer (and its error) stand
    assert C.knn_mean_distances(np.array([[0.0, 0.0, np.nan]] * 5), 2) is None
