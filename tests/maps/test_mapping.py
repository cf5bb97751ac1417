"""Cost maps on the synthetic scene, against its analytic geometry."""

from __future__ import annotations

import numpy as np
import pytest

from ipmap.config import FusionConfig
from ipmap.fusion.voxels import fuse
from ipmap.maps.build import MapConfig, build_cost_map
from ipmap.maps.costmap import OBSTACLE, UNKNOWN, CostMap
from ipmap.sim.synth import load_scene_spec
from ipmap.sources import open_source


@pytest.fixture(scope="module")
def garage(demo_scene):
    seq = open_source(demo_scene)
    res = fuse(seq, FusionConfig(voxel_size_m=0.05))
    spec = load_scene_spec(demo_scene)
    return seq, res, spec


@pytest.fixture(scope="module")
def garage_map(garage):
    seq, res, _ = garage
    cm, summary = build_cost_map(res.points, MapConfig(), trajectory_xyz=seq.T_world_cam[:, :3, 3])
    return cm


def _near_path(spec, cm, max_dist_m, n=4000, seed=0):
    """Random cell centres within max_dist_m of the robot path, away from the walls."""
    rng = np.random.default_rng(seed)
    a, b = spec.path_radii_m
    s = rng.uniform(0, 2 * np.pi, n)
    r = rng.uniform(-max_dist_m, max_dist_m, n)
    xy = np.stack([(a + r) * np.cos(s), (b + r) * np.sin(s)], 1)
    ij = cm.grid.cell_of(xy)
    return cm.grid.cell_to_world(ij)


def observed_obstacles(spec, points, min_points=20):
    """Primitives of obstacle height that the recording actually saw (>= min_points on them)."""
    d_surface = spec.surface_distance(points)
    seen = points[(d_surface < 0.03) & (points[:, 2] > 0.25) & (points[:, 2] < 0.65)]
    boxes, cyls = spec.obstacles_between(0.2, 0.7)
    out = []
    for prim in [*boxes, *cyls]:
        if hasattr(prim, "lo"):
            lo, hi = np.asarray(prim.lo[:2]) - 0.05, np.asarray(prim.hi[:2]) + 0.05
            on = np.all((seen[:, :2] >= lo) & (seen[:, :2] <= hi), axis=1)
        else:
            on = np.hypot(seen[:, 0] - prim.x, seen[:, 1] - prim.y) < prim.radius + 0.05
        if on.sum() >= min_points:
            out.append((prim, seen[on]))
    return out


def test_esdf_matches_analytic_footprint_distance(garage, garage_map):
    _, _, spec = garage
    cm = garage_map
    xy = _near_path(spec, cm, 1.5)
    truth, closest = spec.footprint_closest(xy, 0.2, 0.7)
    # Compare where the nearest obstacle edge was observed (an obstacle cell next to it):
    # a short recording sees only some faces of some boxes.
    from scipy import ndimage

    near_obstacle = ndimage.binary_dilation(cm.layer("occupancy") == OBSTACLE, iterations=1)
    ij = np.clip(cm.grid.cell_of(closest), 0, np.array(cm.grid.shape) - 1)
    observed = near_obstacle[ij[:, 0], ij[:, 1]]
    esdf = cm.lookup("esdf", xy)
    free = (truth > 0.1) & observed
    err = np.abs(esdf[free] - truth[free])
    assert free.sum() > 2000
    one_cell = cm.resolution_m + 1e-6
    assert np.mean(err <= one_cell) >= 0.95, (np.mean(err <= one_cell), err.max())
    assert err.max() <= 1.25 * one_cell
    # measured to the surface, not to cell centres (before: 3 cm short); the sample also holds
    # cells whose nearest pillar face was only partly seen, which read long
    assert np.median(err) <= 0.3 * cm.resolution_m
    # and it is not trivially satisfied: the distances span metres
    assert truth[free].max() > 1.5


def test_occupancy_finds_every_tall_obstacle_and_no_phantoms(garage, garage_map):
    _, res, spec = garage
    cm = garage_map
    occ = cm.layer("occupancy")
    n_checked = 0
    for _, pts_on in observed_obstacles(spec, res.points):
        n_checked += 1
        ij = cm.grid.cell_of(pts_on[:, :2])
        assert (occ[ij[:, 0], ij[:, 1]] == OBSTACLE).mean() > 0.9
    assert n_checked >= 10
    # every obstacle cell is on (or within a cell of) a real obstacle footprint
    ii, jj = np.nonzero(occ == OBSTACLE)
    centres = cm.grid.cell_to_world(np.stack([ii, jj], 1))
    assert spec.footprint_distance(centres, 0.2, 0.7).max() <= 1.5 * cm.resolution_m


def test_low_boxes_and_overhangs_are_free(garage, garage_map):
    _, _, spec = garage
    cm = garage_map
    tall = lambda xy: spec.footprint_distance(xy, 0.2, 0.7)  # noqa: E731
    checked = 0
    for b in spec.boxes:
        if b.label not in ("low", "overhang"):
            continue
        xs = np.arange(b.lo[0] + 0.1, b.hi[0] - 0.05, 0.05)
        ys = np.arange(b.lo[1] + 0.1, b.hi[1] - 0.05, 0.05)
        X, Y = np.meshgrid(xs, ys)
        xy = np.stack([X.ravel(), Y.ravel()], 1)
        xy = xy[tall(xy) > 0.1]
        vals = cm.lookup("occupancy", xy, outside=UNKNOWN)
        observed = vals != UNKNOWN
        if observed.sum() < 10:
            continue
        checked += 1
        assert not np.any(vals[observed] == OBSTACLE), b.label
    assert checked >= 2


def test_ramp_relative_works_absolute_fails(ramp_scene):
    seq = open_source(ramp_scene)
    res = fuse(seq)
    spec = load_scene_spec(ramp_scene)
    x0, x1, slope = spec.ramp
    base_h = seq.T_world_base[:, 2, 3]
    out = {}
    for mode in ("relative", "absolute"):
        cfg = MapConfig()
        cfg.terrain.mode = mode
        cm, _ = build_cost_map(res.points, cfg, base_heights=base_h)
        occ = cm.layer("occupancy")
        ii, jj = np.nonzero(occ == OBSTACLE)
        centres = cm.grid.cell_to_world(np.stack([ii, jj], 1))
        phantom = spec.footprint_distance(centres, 0.2, 0.7) > 0.15
        out[mode] = (cm, phantom.sum())
    cm, phantoms = out["relative"]
    assert phantoms == 0
    # the ground height layer follows the ramp where the ground was observed
    occ = cm.layer("occupancy")
    xs, ys = cm.grid.cell_centres()
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    free = occ == 0
    err = np.abs(cm.layer("ground_height")[free] - spec.ground_height(X[free]))
    assert np.percentile(err, 95) < 0.05
    assert cm.layer("ground_height").max() > 0.4  # the plateau is ~0.56 m up
    # absolute (iPlanner's flat-world rule) turns the upper ramp into obstacles
    assert out["absolute"][1] > 500


def test_empty_obstacles_is_a_clear_error():
    from ipmap.errors import DataError

    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(0, 5, (5000, 2)), rng.normal(0, 0.005, 5000)]
    with pytest.raises(DataError, match="no obstacle points"):
        build_cost_map(floor)
    with pytest.raises(DataError, match="empty"):
        build_cost_map(np.full((10, 3), np.nan))


def test_map_file_round_trip_and_sampling(garage_map, tmp_path):
    cm = garage_map
    cm.save(tmp_path / "map.h5")
    back = CostMap.load(tmp_path)
    assert back.layers.keys() == cm.layers.keys()
    for k in cm.layers:
        np.testing.assert_array_equal(back.layers[k], cm.layers[k])
    np.testing.assert_allclose(back.grid.origin_xy, cm.grid.origin_xy)
    assert back.metadata["ipmap_version"]
    assert back.metadata["map_config"]["cost"]["model"] == "esdf"
    # bilinear sampling equals the lookup at cell centres and interpolates in between
    ij = np.array([[100, 120], [250, 260], [300, 10]])
    xy = cm.grid.cell_to_world(ij)
    np.testing.assert_allclose(cm.sample("cost", xy), cm.lookup("cost", xy), rtol=1e-6)
    mid = cm.grid.cell_to_world(np.array([[100.5, 120.0]]))
    c = cm.layer("cost")
    assert cm.sample("cost", mid)[0] == pytest.approx((c[100, 120] + c[101, 120]) / 2, rel=1e-5)
    assert np.isnan(cm.sample("cost", np.array([[1e4, 0.0]]))[0])


@pytest.mark.parametrize("shape", [(1, 1), (3, 1000), (1000, 3), (530, 530), (2000, 700)])
def test_layers_are_stored_as_plain_hdf5_gzip_and_shuffle(tmp_path, shape):
    """map.h5's layers are compressed by ipmap (libdeflate, beside the preview) into HDF5's own
    shuffle + gzip chunks: any HDF5 reader gets the exact values, and the same map gives the
    same file."""
    import h5py

    from ipmap.maps.costmap import Grid2D

    rng = np.random.default_rng(len(shape) + shape[0])
    grid = Grid2D(np.array([0.0, 0.0]), 0.05, shape)
    layers = {
        "cost": rng.normal(size=shape).astype(np.float32),
        "occupancy": rng.integers(-1, 2, shape).astype(np.int8),
        "traversable": rng.integers(0, 2, shape).astype(np.uint8),
        "obstacle_points": rng.integers(0, 1000, shape).astype(np.int32),
    }
    layers["cost"][0, 0] = np.nan
    cm = CostMap(grid, layers)
    cm.save(tmp_path / "a.h5")
    cm.save(tmp_path / "b.h5")
    assert (tmp_path / "a.h5").read_bytes() == (tmp_path / "b.h5").read_bytes()
    with h5py.File(tmp_path / "a.h5") as f:
        for name, arr in layers.items():
            d = f["layers"][name]
            assert d.compression == "gzip" and d.shuffle and d.dtype == arr.dtype
            np.testing.assert_array_equal(d[()], arr)
            assert d.chunks[1] == shape[1] and d.id.get_storage_size() > 0


def test_esdf_cost_shape():
    from ipmap.maps.cost_models import CostConfig, esdf_cost

    cfg = CostConfig()
    d = np.array([-0.2, 0.0, 0.15, 0.3, 0.55, 0.8, 2.0])
    c = esdf_cost(d, None, cfg)
    assert c[-1] == 0 and c[-2] == 0  # beyond r + inflation
    assert c[3] == pytest.approx(1.0)
    assert c[1] == pytest.approx(cfg.obstacle_cost)
    assert np.all(np.diff(c[:-1]) < 0)  # strictly decreasing towards free space
    assert c[0] > c[1]  # keeps rising inside obstacles
    eps = 1e-4
    left = esdf_cost(np.array([0.3 - eps]), None, cfg)[0]
    right = esdf_cost(np.array([0.3 + eps]), None, cfg)[0]
    assert abs(left - right) < 1e-2  # continuous (and C1) at the robot radius


def test_3d_esdf_against_analytic_plane():
    from ipmap.maps.esdf import esdf_3d

    vm = 0.1
    xs, ys = np.meshgrid(np.arange(0, 20), np.arange(0, 20))
    vox = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size, int)], 1)  # floor at z voxel 0
    sdf, origin = esdf_3d(vox, vm, np.array([0.0, 0.0, 0.0]), np.array([1.95, 1.95, 1.0]))
    k = 7
    z_centre = origin[2] + k * vm
    # voxels without points: the surface is at their centres
    assert sdf[10, 10, k] == pytest.approx(z_centre - 0.5 * vm, abs=1e-6)
    assert sdf[5, 5, 0] < 0
    # with points, the distance is to the points: a plane at z = 0.033 inside voxel 0
    g = np.arange(0.0, 2.0, 0.02)
    X, Y = np.meshgrid(g, g)
    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 0.033)], 1)
    sdf, origin = esdf_3d(
        None, vm, np.array([0.0, 0.0, -0.3]), np.array([1.95, 1.95, 1.0]), points=pts
    )
    kz = np.arange(sdf.shape[2])
    zc = origin[2] + kz * vm
    above = zc > 0.1
    np.testing.assert_allclose(sdf[10, 10, above], zc[above] - 0.033, atol=2e-3)
