"""Map fidelity against analytic truth: solid interiors, ramps, platforms, stairs, a floor
offset, and distances measured to the surface (2-D and 3-D).

Each scene of :mod:`ipmap.sim.synth` is rendered (few frames), fused and mapped once per module.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from ipmap.config import FusionConfig
from ipmap.fusion.voxels import fuse
from ipmap.maps.build import MapConfig, build_cost_map
from ipmap.maps.costmap import FREE, OBSTACLE, UNKNOWN, CostMap
from ipmap.sim.synth import (
    block_scene,
    box_sdf,
    cylinder_sdf,
    ramp_platform_scene,
    stairs_scene,
    write_demo_scene,
)
from ipmap.sources import open_source

RES = 0.05


def _build(folder, spec, frames, dz=0.0, esdf_3d_voxel_m=None):
    write_demo_scene(folder, n_frames=frames, spec=spec)
    seq = open_source(folder)
    res = fuse(seq, FusionConfig(voxel_size_m=RES))
    pts = res.points + [0.0, 0.0, dz]
    traj = seq.T_world_cam[:, :3, 3] + [0.0, 0.0, dz]
    cfg = MapConfig()
    if esdf_3d_voxel_m:
        cfg.esdf_3d, cfg.esdf_3d_voxel_m = True, esdf_3d_voxel_m
    cm, _ = build_cost_map(pts, cfg, trajectory_xyz=traj)
    return cm, spec, pts


@pytest.fixture(scope="module")
def blocks(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("blocks") / "s", block_scene(), 48, esdf_3d_voxel_m=0.1)


@pytest.fixture(scope="module")
def ramp(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("ramp") / "s", ramp_platform_scene(), 30)


@pytest.fixture(scope="module")
def stairs(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("stairs") / "s", stairs_scene(), 24)


def _centres(cm):
    xs, ys = cm.grid.cell_centres()
    return np.meshgrid(xs, ys, indexing="ij")


def _in_box(X, Y, b, margin=0.0):
    return (
        (b.lo[0] + margin <= X)
        & (b.hi[0] - margin >= X)
        & (b.lo[1] + margin <= Y)
        & (b.hi[1] - margin >= Y)
    )


def _seen_solids(cm, spec):
    """Tall boxes whose faces the recording saw (a fifth of the footprint's rim is
    obstacle)."""
    X, Y = _centres(cm)
    occ = cm.layer("occupancy")
    out = []
    for b in spec.boxes:
        if b.label not in ("box", "block"):
            continue
        rim = _in_box(X, Y, b) & ~_in_box(X, Y, b, RES)
        if (occ[rim] == OBSTACLE).mean() >= 0.2:
            out.append((b, rim))
    return out


def test_solid_obstacles_have_no_cost_valley_and_are_inside(blocks):
    cm, spec, _ = blocks
    X, Y = _centres(cm)
    cost, sdf, occ = cm.layer("cost"), cm.layer("esdf"), cm.layer("occupancy")
    solids = _seen_solids(cm, spec)
    assert len(solids) >= 6 and any(b.label == "block" for b, _ in solids)
    valleys, deep_cells, deep_inside = 0, 0, 0
    for b, rim in solids:
        centre = cm.lookup("cost", np.array([[(b.lo[0] + b.hi[0]) / 2, (b.lo[1] + b.hi[1]) / 2]]))[
            0
        ]
        faces = float(np.median(cost[rim & (occ == OBSTACLE)]))
        valleys += centre < faces
        deep = _in_box(X, Y, b, 2.01 * RES)  # more than two cells inside
        deep_cells += deep.sum()
        deep_inside += (sdf[deep] <= 0).sum()
    assert valleys == 0
    assert deep_inside / deep_cells >= 0.9, deep_inside / deep_cells
    # the cost rises inwards: along a line from a face to the centre of the 3 m block
    block = next(b for b, _ in solids if b.label == "block")
    xs = np.arange(block.lo[0] + 0.05, 0.0, 0.05)
    line = cm.lookup("cost", np.stack([xs, np.zeros_like(xs)], 1))
    assert np.all(np.diff(line) >= -1e-3)


def test_unknown_stays_unknown_where_nothing_was_seen(blocks):
    cm, spec, _ = blocks
    occ = cm.layer("occupancy")
    # the map border (beyond the walls) is unknown, not solid
    border = np.concatenate([occ[0], occ[-1], occ[:, 0], occ[:, -1]])
    assert np.all(border == UNKNOWN)
    # obstacle cells lie on real obstacles: inferred interiors add none elsewhere
    ii, jj = np.nonzero(occ == OBSTACLE)
    centres = cm.grid.cell_to_world(np.stack([ii, jj], 1))
    assert spec.footprint_distance(centres, 0.2, 0.7).max() <= 1.5 * RES


def _free_cell_errors(cm, spec):
    """Signed error of the 2-D ESDF on observed free cells whose nearest obstacle edge was
    observed (a short recording does not see every face)."""
    X, Y = _centres(cm)
    occ, sdf = cm.layer("occupancy"), cm.layer("esdf")
    free = occ == FREE
    xy = np.stack([X[free], Y[free]], 1)
    truth, closest = spec.footprint_closest(xy, 0.2, 0.7)
    near_obstacle = ndimage.binary_dilation(occ == OBSTACLE)
    ij = np.clip(cm.grid.cell_of(closest), 0, np.array(cm.grid.shape) - 1)
    seen = near_obstacle[ij[:, 0], ij[:, 1]] & (truth > 0)
    return sdf[free][seen] - truth[seen], truth[seen]


def test_esdf_2d_is_measured_to_the_surface(blocks):
    cm, spec, _ = blocks
    err, truth = _free_cell_errors(cm, spec)
    assert len(err) > 20000 and truth.max() > 2.0
    assert np.mean(np.abs(err) <= RES) >= 0.95
    assert np.median(np.abs(err)) <= 0.01
    assert abs(np.median(err)) <= 0.005  # no bias towards the obstacles


@pytest.mark.slow
def test_esdf_3d_is_measured_to_the_surface(blocks):
    cm, spec, pts = blocks
    sdf, origin, vm = cm.esdf3d, cm.esdf3d_origin, cm.esdf3d_voxel_m
    rng = np.random.default_rng(0)
    idx = np.unravel_index(rng.integers(0, sdf.size, 300_000), sdf.shape)
    P = origin + np.stack(idx, 1) * vm
    val = sdf[idx]
    signed = spec.surface_distance(P) * np.where(P[:, 2] >= 0, 1.0, -1.0)
    for b in spec.boxes:
        signed = np.minimum(signed, box_sdf(P, b))
    for c in spec.cylinders:
        signed = np.minimum(signed, cylinder_sdf(P, c))
    from scipy.spatial import cKDTree

    # free samples 0.05-3 m from the surface whose nearest surface point was observed
    d_pts, _ = cKDTree(pts).query(P, distance_upper_bound=3.5)
    free = (signed > 0.05) & (signed < 3.0) & (np.abs(d_pts - signed) < 1.5 * RES)
    err = val[free] - signed[free]
    assert free.sum() > 20000
    assert np.mean(np.abs(err) <= vm) >= 0.95, np.mean(np.abs(err) <= vm)
    assert np.median(np.abs(err)) <= 0.2 * vm
    # and negative inside the solids the camera saw: the 3 m block, 0.3-1.5 m up
    inside = (np.abs(P[:, 0]) < 1.3) & (np.abs(P[:, 1]) < 1.3) & (P[:, 2] > 0.3) & (P[:, 2] < 1.5)
    assert inside.sum() > 100
    assert np.mean(val[inside] <= 0) >= 0.9


def test_low_boxes_are_traversable(blocks):
    cm, spec, _ = blocks
    X, Y = _centres(cm)
    occ, trav = cm.layer("occupancy"), cm.layer("traversable")
    lows = [b for b in spec.boxes if b.label == "low"]
    assert lows and all(b.hi[2] == pytest.approx(0.15) for b in lows)
    for b in lows:
        on = _in_box(X, Y, b, RES) & (occ != UNKNOWN)
        assert on.sum() > 50
        assert not np.any(occ[on] == OBSTACLE)
        assert trav[on].mean() >= 0.9


def _ramp_figures(cm, spec):
    X, Y = _centres(cm)
    occ, cost = cm.layer("occupancy"), cm.layer("cost")
    w = spec.wedges[0]
    plat = next(b for b in spec.boxes if b.label == "platform")
    top = (w.x0 + 0.3 <= X) & (plat.hi[0] - 0.3 >= X) & (np.abs(Y) <= w.y1 - 0.3)
    tall = np.zeros(occ.shape, bool)
    for b in spec.boxes:
        if b.label == "box":
            tall |= _in_box(X, Y, b)
    ratio = cost[top].mean() / cost[tall].mean()
    # side drop-offs higher than 0.3 m: an obstacle cell within a cell of the lip
    xs = np.arange(w.x0, plat.hi[0], RES)
    xs = xs[spec.support_height(xs, np.zeros_like(xs)) > 0.3]
    hits = []
    for y in (w.y0, w.y1):
        ij = cm.grid.cell_of(np.stack([xs, np.full_like(xs, y)], 1))
        near = ndimage.binary_dilation(occ == OBSTACLE, np.ones((3, 3), bool))
        hits.append(near[ij[:, 0], ij[:, 1]])
    dropoffs = float(np.mean(np.concatenate(hits)))
    seen_top = top & (occ != UNKNOWN)
    g_err = np.abs(
        cm.layer("ground_height")[seen_top] - spec.support_height(X[seen_top], Y[seen_top])
    )
    return ratio, dropoffs, g_err, seen_top


def test_ramp_and_platform_are_ground_with_obstacle_drop_offs(ramp):
    cm, spec, _ = ramp
    ratio, dropoffs, g_err, seen_top = _ramp_figures(cm, spec)
    assert ratio <= 0.25, ratio
    assert dropoffs >= 0.9, dropoffs
    assert np.percentile(g_err, 95) <= 0.03
    assert np.mean(cm.layer("occupancy")[seen_top] == OBSTACLE) <= 0.02
    assert cm.layer("traversable")[seen_top].mean() >= 0.9


@pytest.mark.parametrize("dz", [-0.5, 1.3])
def test_floor_offset_gives_the_same_map(ramp, dz):
    cm0, spec, pts = ramp
    seq_traj = cm0.trajectory_xyz + [0.0, 0.0, dz]
    cm, _ = build_cost_map(pts + [0.0, 0.0, dz], MapConfig(), trajectory_xyz=seq_traj)
    assert np.mean(cm.layer("occupancy") == cm0.layer("occupancy")) >= 0.999
    np.testing.assert_allclose(
        cm.layer("ground_height"), cm0.layer("ground_height") + dz, atol=2e-3
    )
    ratio, dropoffs, *_ = _ramp_figures(cm, spec)
    assert ratio <= 0.25 and dropoffs >= 0.9, (ratio, dropoffs)


def test_each_stair_riser_is_an_obstacle_edge(stairs):
    cm, spec, _ = stairs
    occ = cm.layer("occupancy")
    near = ndimage.binary_dilation(occ == OBSTACLE, np.ones((3, 3), bool))
    steps = [b for b in spec.boxes if b.label == "stair"]
    assert len(steps) == 5 and steps[0].hi[2] == pytest.approx(0.17)
    ys = np.arange(-0.9, 0.9, RES)
    for b in steps:
        ij = cm.grid.cell_of(np.stack([np.full_like(ys, b.lo[0]), ys], 1))
        assert near[ij[:, 0], ij[:, 1]].mean() >= 0.9, b
    # the floor in front of the flight stays free and traversable
    X, Y = _centres(cm)
    front = (X > -1.5) & (X < -0.5) & (np.abs(Y) < 0.8) & (occ != UNKNOWN)
    assert front.sum() > 100
    assert np.all(occ[front] == FREE) and cm.layer("traversable")[front].mean() >= 0.95


def test_terrain_layers_are_saved_and_rendered(ramp, tmp_path):
    from ipmap.inspect.render import LAYERS, render_layer, render_panel

    cm, _, _ = ramp
    cm.save(tmp_path / "map.h5")
    back = CostMap.load(tmp_path)
    for name in ("slope", "step", "traversable"):
        np.testing.assert_array_equal(back.layer(name), cm.layer(name))
        assert name in LAYERS
        assert render_layer(back, name).ndim == 3
    import h5py

    with h5py.File(tmp_path / "map.h5") as f:
        assert f["layers/slope"].attrs["units"] == "rad"
        assert f["layers/step"].attrs["units"] == "m"
    assert render_panel(back).shape[0] > render_layer(back, "cost").shape[0] * 3
    # the slope on the ramp is its analytic 5.7 degrees
    X, Y = _centres(cm)
    on_ramp = (X > -5.0) & (X < 1.0) & (np.abs(Y) < 0.8) & (cm.layer("occupancy") == FREE)
    assert np.median(cm.layer("slope")[on_ramp]) == pytest.approx(np.arctan(0.1), abs=0.01)


def test_terrain_options_from_the_cli(ramp, tmp_path):
    from ipmap.formats.ply import write_ply
    from tests.support import run_cli

    _, _, pts = ramp
    write_ply(tmp_path / "cloud.ply", pts[::4])
    res = run_cli(
        "build-cost-map",
        tmp_path / "cloud.ply",
        "-o",
        tmp_path / "map",
        "--max-step",
        "0.5",
        "--max-slope",
        "0.2",
    )
    assert res.exit_code == 0, res.output
    cm = CostMap.load(tmp_path / "map")
    assert cm.setting("terrain", "max_step_m") == 0.5
    assert cm.setting("terrain", "max_slope_rad") == 0.2
    res = run_cli("render", tmp_path / "map", "-o", tmp_path / "t.png", "--layer", "traversable")
    assert res.exit_code == 0, res.output
    assert (tmp_path / "t.png").stat().st_size > 1000
