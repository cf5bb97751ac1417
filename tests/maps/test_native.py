"""The C map kernels (terrain, exact distance transforms) against their numba twins: the same
maps, bit for bit, and arguments checked before they reach C."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from ipmap import _native
from ipmap.config import FusionConfig, SourceConfig
from ipmap.errors import ConfigError
from ipmap.fusion.voxels import fuse
from ipmap.maps import _ckernels as C
from ipmap.maps import esdf, terrain
from ipmap.maps.build import MapConfig, build_cost_map
from ipmap.maps.cost_models import CostConfig
from ipmap.maps.terrain import TerrainConfig
from ipmap.sources import open_source
from tests.support import shared

if not C.load():
    if os.environ.get("CI"):
        pytest.fail("the C map kernels were not built (is there a C compiler?)")
    pytest.skip("the C map kernels were not built (no C compiler)", allow_module_level=True)


@pytest.fixture
def kernels(monkeypatch):
    """kernels(choice) -> (terrain's, esdf's) kernels as IPMAP_KERNELS=choice picks them."""

    def pick(choice: str):
        monkeypatch.setenv(_native.KERNELS_ENV, choice)
        terrain._kernels.cache_clear()
        esdf._kernels.cache_clear()
        return terrain._kernels(), esdf._kernels()

    yield pick
    terrain._kernels.cache_clear()
    esdf._kernels.cache_clear()


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal bit for bit (NaN included), in dtype and shape too."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind == "f":
        return np.array_equal(a.view(f"i{a.itemsize}"), b.view(f"i{b.itemsize}"))
    return np.array_equal(a, b)


def _maps(points, traj, cfg, kernels, choice):
    kernels(choice)
    cm, _ = build_cost_map(points, cfg, base_heights=traj[:, 2] - 0.5, trajectory_xyz=traj)
    return cm


@pytest.mark.parametrize(
    "scene, mode, model",
    [
        ("demo", "relative", "esdf"),
        ("demo", "absolute", "iplanner"),
        ("3dmatch", "relative", "esdf"),
    ],
)
def test_cost_map_is_bit_identical_either_way(scene, mode, model, demo_scene, kernels):
    seq = open_source(
        shared("3dmatch") if scene == "3dmatch" else demo_scene, SourceConfig(max_frames=20)
    )
    if scene == "3dmatch":  # z up: 3DMatch's camera frame has y down
        seq.T_world_cam = np.einsum("ij,njk->nik", _y_down_to_z_up(), seq.T_world_cam)
    points = fuse(seq, FusionConfig(voxel_size_m=0.05)).points
    traj = seq.T_world_cam[:, :3, 3]
    cfg = MapConfig(
        terrain=TerrainConfig(mode=mode),
        cost=CostConfig(model=model, resolution_m=0.05),
        esdf_3d=model == "esdf",
        esdf_3d_voxel_m=0.1,
    )
    c = _maps(points, traj, cfg, kernels, "c")
    n = _maps(points, traj, cfg, kernels, "numba")
    assert set(c.layers) == set(n.layers)
    for name in c.layers:
        assert _same(c.layers[name], n.layers[name]), name
    if cfg.esdf_3d:
        assert c.esdf3d is not None and np.isfinite(c.esdf3d).any()
        assert _same(c.esdf3d, n.esdf3d)
    # a map that means something: obstacles, free cells and a support surface
    assert 0 < np.count_nonzero(c.layers["occupancy"] == 1) < c.layers["occupancy"].size


def _y_down_to_z_up() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]
    return T


def test_terrain_kernels_are_bit_identical_on_random_grids(kernels):
    rng = np.random.default_rng(7)
    (tc, _), (tn, _) = kernels("c"), kernels("numba")
    nx, ny = 37, 53
    # cell_quantiles: sorted keys of random cells and heights
    keys = np.sort(rng.integers(0, nx * ny << 12, 5000)).astype(np.int64)
    for top in (None, True):
        res = [
            (np.full(nx * ny, np.nan), np.full(nx * ny, np.nan) if top else None) for _ in range(2)
        ]
        for k, (out, t) in zip((tc, tn), res, strict=True):
            k.cell_quantiles(keys, 12, 0.3, -0.25, 400, out, t)
        assert _same(res[0][0], res[1][0]) and (top is None or _same(res[0][1], res[1][1]))
    # heights with steps, NaN-free as terrain passes them; a sparse support set
    filled = np.round(rng.normal(0, 0.2, (nx, ny)), 2) + (np.arange(ny) > 20) * 0.3
    linkable = rng.random((nx, ny)) < 0.8
    assert _same(tc.link_labels(filled, linkable, 0.15), tn.link_labels(filled, linkable, 0.15))
    support = rng.random((nx, ny)) < 0.6
    halves = np.array([0, 1, 2, 7], np.int64)
    fits = tc.plane_fit(filled, support, halves), tn.plane_fit(filled, support, halves)
    for a, b in zip(*fits, strict=True):
        assert _same(a, b) and np.isfinite(a).any() and np.isnan(a).any()
    gx, gy = tc.plane_fit(filled, support, np.array([2], np.int64))
    limit = np.where(rng.random((nx, ny)) < 0.5, 0.1, 0.2)
    observed = support | (rng.random((nx, ny)) < 0.2)
    top = filled + rng.random((nx, ny)) * 0.5
    out = []
    for k in (tc, tn):
        edge, off = np.zeros((nx, ny), bool), np.zeros((nx, ny, 2), np.float32)
        k.edges(filled, top, observed, support, limit, gx[0], gy[0], 0.8, 4, edge, off)
        out.append((edge, off))
    assert _same(out[0][0], out[1][0]) and out[0][0].any()
    assert _same(out[0][1], out[1][1]) and out[0][1].any()


@pytest.mark.parametrize("shape", [(1, 1, 1), (5, 1, 1), (1, 7, 3), (23, 17, 9), (40, 31, 1)])
def test_feature_transform_is_exact_and_bit_identical(shape, kernels):
    rng = np.random.default_rng(sum(shape))
    occ = rng.random(shape) < 0.03
    (_, ec), (_, en) = kernels("c"), kernels("numba")
    d_n, f_n = en.ft[0](occ)
    for k in (ec.ft[0], ec.ft[1]):  # serial, and threads over grid lines
        d, f = k(occ)
        assert _same(d, d_n) and _same(f, f_n)
    if occ.any():  # against scipy's exact transform
        ref = ndimage.distance_transform_edt(~occ)
        np.testing.assert_allclose(np.sqrt(d_n), ref, rtol=1e-6)
        assert occ.ravel()[f_n.ravel()].all()
    else:
        assert np.isinf(d_n).all() and (f_n == -1).all()
    sub = rng.uniform(-0.5, 0.5, shape + (3,)).astype(np.float32)
    ref_sd = en.sd[0](d_n, f_n, occ, sub, 4.0)
    for k in (ec.sd[0], ec.sd[1]):
        assert _same(k(d_n, f_n, occ, sub, 4.0), ref_sd)


def test_signed_distance_of_a_volume_uses_threads_and_agrees(kernels, monkeypatch):
    """Above the parallel threshold the C passes run over several threads: same values."""
    rng = np.random.default_rng(3)
    occ = np.zeros((60, 50, 40), bool)
    occ[rng.integers(0, 60, 300), rng.integers(0, 50, 300), rng.integers(0, 40, 300)] = True
    got = {}
    for choice in ("c", "numba"):
        kernels(choice)
        monkeypatch.setattr(esdf, "_PARALLEL_CELLS", 1000)
        got[choice] = esdf.signed_distance(occ, 0.05, depth_to_surface=True)
    assert _same(got["c"], got["numba"])


def test_bad_arguments_never_reach_c():
    g = np.zeros((4, 5))
    b = np.zeros((4, 5), bool)
    with pytest.raises(TypeError, match="C-contiguous float64"):
        C.link_labels(g.astype(np.float32), b, 0.1)
    with pytest.raises(ValueError, match="shape"):
        C.link_labels(g, np.zeros((5, 4), bool), 0.1)
    with pytest.raises(TypeError, match="C-contiguous"):
        C.plane_fit(np.zeros((4, 10))[:, ::2], b, np.array([1]))
    with pytest.raises(ValueError, match="half-widths must lie"):
        C.plane_fit(g, b, np.array([-1], np.int64))
    with pytest.raises(ValueError, match="read-only"):
        edge = np.zeros((4, 5), bool)
        edge.flags.writeable = False
        C.edges(g, g, b, b, g, g, g, 1.0, 2, edge, np.zeros((4, 5, 2), np.float32))
    occ = np.zeros((3, 3, 3), bool)
    with pytest.raises(ValueError, match="3-D"):
        C.feature_transform(np.zeros((3, 3), bool))
    with pytest.raises(ValueError, match="outside the grid"):
        C.surface_distance(
            np.zeros((3, 3, 3), np.float32),
            np.full((3, 3, 3), 99, np.int32),
            occ,
            np.zeros((3, 3, 3, 3), np.float32),
            4.0,
        )


def test_kernel_choice(monkeypatch, kernels):
    monkeypatch.setenv(_native.KERNELS_ENV, "fortran")
    terrain._kernels.cache_clear()
    with pytest.raises(ConfigError, match="IPMAP_KERNELS='fortran'"):
        terrain._kernels()
    monkeypatch.setattr(C, "load", lambda: False)  # as where no C compiler built it
    kernels("auto")
    assert terrain._kernels().cell_quantiles is not C.cell_quantiles
    with pytest.raises(ConfigError, match="were not built"):
        kernels("c")


def test_a_missing_library_is_refused_before_any_work(demo_scene, tmp_path, monkeypatch):
    """Found by probing: with IPMAP_KERNELS=c and the map library missing, build-cost-map
    fused the whole recording first and then failed, leaving the cloud behind."""
    from ipmap.pipeline import build_map

    monkeypatch.setattr(C, "load", lambda: False)
    monkeypatch.setenv(_native.KERNELS_ENV, "c")
    with pytest.raises(ConfigError, match="C map kernels were not built"):
        build_map(demo_scene, tmp_path / "map")
    assert not (tmp_path / "map").exists()


def test_the_iplanner_job_never_imports_numba(demo_scene, tmp_path):
    """What the C kernels are for: ``build-cost-map --iplanner-out`` starts without numba's
    0.3-0.5 s and 100 MB (nor scipy.spatial's 0.07 s), and the modules the command line
    loads lazily (cli._LazySubmodules) are never loaded."""
    code = (
        "import sys; from cli.main import cli;"
        f"cli([{str(demo_scene)!r}, '-o', {str(tmp_path / 'map')!r}, '--cost-model', 'iplanner',"
        f"'--terrain', 'absolute', '--iplanner-out', {str(tmp_path / 'out' / 'env')!r},"
        "'--esdf-3d'], standalone_mode=False);"
        "from cli import _LazySubmodules;"
        "lazy = {type(sys.modules[m]).__name__ for m in _LazySubmodules.names};"
        "assert lazy == {'_LazyModule'}, lazy;"
        "assert 'scipy.spatial' not in sys.modules;"
        "print('numba' in sys.modules)"
    )
    code = code.replace("cli([", "cli(['build-cost-map', ")
    env = {**os.environ, _native.KERNELS_ENV: "auto"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=os.getcwd()
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"


def test_found_by_probing_out_of_range_integers_and_non_arrays_are_refused():
    """Found by a hostile probe: ctypes wrapped integers beyond int64 silently, huge window
    half-widths overflowed in C, and lists failed with AttributeErrors."""
    k = np.arange(4, dtype=np.int64)
    with pytest.raises(ValueError, match="span"):
        C.cell_quantiles(k, 2, 0.5, 0.0, 2**70, np.zeros(4), None)
    g, b = np.zeros((4, 5)), np.zeros((4, 5), bool)
    with pytest.raises(ValueError, match="half-widths"):
        C.plane_fit(g, b, np.array([2**62], np.int64))
    edge, off = np.zeros((4, 5), bool), np.zeros((4, 5, 2), np.float32)
    with pytest.raises(ValueError, match="reach"):
        C.edges(g, g, b, b, g, g, g, 1.0, 2**70, edge, off)
    with pytest.raises(TypeError, match="filled: a numpy array"):
        C.link_labels([[0.0]], b, 0.1)
    with pytest.raises(TypeError, match="occ: a numpy array"):
        C.feature_transform([[[True]]])
    misaligned = np.frombuffer(bytearray(8 * 20 + 1), np.uint8)[1:].view(np.float64).reshape(4, 5)
    with pytest.raises(TypeError, match="aligned"):
        C.link_labels(misaligned, b, 0.1)


def _cell_low_quantile_numpy(ij, z, shape, q, span_m=None):
    """terrain._cell_low_quantile as numpy passes (0.7.0), the reference of its kernels."""
    lin = ij[:, 0] * shape[1] + ij[:, 1]
    z0 = float(z.min())
    zq = np.round((z - z0) * 1000.0).astype(np.int64)
    bits = max(1, int(zq.max()).bit_length())
    keys = np.sort((lin << bits) | zq)
    cell = keys >> bits
    starts = np.flatnonzero(np.concatenate(([True], cell[1:] != cell[:-1])))
    counts = np.diff(np.append(starts, len(cell)))
    pick = starts + np.floor(q * (counts - 1)).astype(np.int64)
    out = np.full(shape[0] * shape[1], np.nan)
    mask = (1 << bits) - 1
    out[cell[starts]] = (keys[pick] & mask) / 1000.0 + z0
    if span_m is None:
        return out.reshape(shape)
    span = int(round(span_m * 1000.0))
    top = np.full(shape[0] * shape[1], np.nan)
    best = np.empty(len(starts), np.int64)
    for r, (s, c, p) in enumerate(zip(starts, counts, pick, strict=True)):
        run = keys[p : s + c] & mask
        best[r] = run[run <= run[0] + span][-1]
    top[cell[starts]] = best / 1000.0 + z0
    return out.reshape(shape), top.reshape(shape)


@pytest.mark.parametrize("case", ["random", "voxel order", "strided z", "one cell", "one point"])
def test_cell_quantiles_are_the_numpy_passes(case, kernels):
    """_cell_low_quantile's two kernels (keys, then the sorted runs), C and numba: the same
    low quantiles and riser tops as the numpy passes they replace, bit for bit."""
    rng = np.random.default_rng(11)
    shape = (41, 29)
    n = {"one point": 1}.get(case, 6000)
    ij = np.c_[rng.integers(0, shape[0], n), rng.integers(0, shape[1], n)].astype(np.int64)
    if case == "one cell":
        ij[:] = (3, 7)
    pts = np.c_[ij.astype(np.float64), np.round(rng.normal(0.3, 0.4, n), 4)]
    if case == "voxel order":  # a fused cloud's order: almost sorted (merge sort path)
        pts = pts[np.lexsort((pts[:, 2], ij[:, 1], ij[:, 0]))]
        ij = pts[:, :2].astype(np.int64)
    z = pts[:, 2] if case == "strided z" else np.ascontiguousarray(pts[:, 2])
    for q in (0.0, 0.2, 0.5, 1.0):
        for span in (None, 0.15):
            want = _cell_low_quantile_numpy(ij, np.ascontiguousarray(z), shape, q, span)
            for which in ("c", "numba"):
                kernels(which)
                got = terrain._cell_low_quantile(ij, z, shape, q, span)
                for g, w in zip(got if span else (got,), want if span else (want,), strict=True):
                    assert _same(g, w), (case, q, span, which)


def test_cell_kernels_refuse_bad_input():
    keys = np.empty(2, np.int64)
    z = np.zeros(2)
    with pytest.raises(ValueError, match="outside the grid"):
        C.cell_keys(np.array([[0, 0], [5, 0]], np.int64), z, 5, 4, 0.0, 4, keys)
    with pytest.raises(ValueError, match="outside the bits"):
        C.cell_keys(np.zeros((2, 2), np.int64), np.array([0.0, 1.0]), 5, 4, 0.0, 4, keys)
    with pytest.raises(ValueError, match="63 bits"):
        C.cell_keys(np.zeros((2, 2), np.int64), z, 1 << 40, 1 << 20, 0.0, 4, keys)
    with pytest.raises(ValueError, match="sorted"):
        C.cell_quantiles(np.array([32, 16], np.int64), 4, 0.5, 0.0, 0, np.zeros(4), None)
    with pytest.raises(ValueError, match="sorted"):
        C.cell_quantiles(np.array([16, 99], np.int64), 4, 0.5, 0.0, 0, np.zeros(4), None)


def test_heights_beyond_the_sort_keys_are_one_data_error():
    """A cloud whose heights span more than the keys can hold in millimetres (a corrupt
    coordinate): one DataError, not overflowing keys."""
    from ipmap.errors import DataError

    ij = np.zeros((3, 2), np.int64)
    z = np.array([0.0, 1.0, 4e15])
    with pytest.raises(DataError, match="heights span 4e\\+15 m"):
        terrain._cell_low_quantile(ij, z, (10, 10), 0.2, 1.0)
