"""Pictures: colour scales, clip marks, ranges, markers and scales, tested on their numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ipmap.inspect.render import (
    END_BGR,
    LAYER_STYLES,
    LEFT_PX,
    OBSTACLE_BGR,
    START_BGR,
    TITLE_PX,
    UNKNOWN_BGR,
    LayerStyle,
    View,
    cell_scale,
    colorize,
    crop_window,
    layer_scale,
    nice_ticks,
    render_layer,
    render_panel,
)
from ipmap.maps.costmap import FREE, OBSTACLE, UNKNOWN, CostMap, Grid2D


def _map(
    layers: dict, res: float = 0.05, model: str | None = "esdf", terrain: str = "relative"
) -> CostMap:
    shape = next(iter(layers.values())).shape
    meta = (
        {
            "map_config": {
                "cost": {"model": model, "robot_radius_m": 0.3},
                "terrain": {"mode": terrain},
            }
        }
        if model
        else {}
    )
    return CostMap(Grid2D(np.array([-1.0, -2.0]), res, shape), layers, metadata=meta)


@pytest.mark.parametrize(
    "lo, hi",
    [
        (0, 26.99),
        (-0.58, 6.56),
        (0.0003, 0.066),
        (-13.0, 13.05),
        (-3.2, -1.1),
        (0, 1),
        (2.5e-4, 3.7e-4),
        (100, 1234),
    ],
)
def test_nice_ticks_are_round_and_cover_the_range(lo, hi):
    t = nice_ticks(lo, hi)
    assert t[0] <= lo and t[-1] >= hi
    assert 3 <= len(t) <= 12
    step = np.diff(t)
    assert np.allclose(step, step[0])
    mant = step[0] / 10 ** math.floor(math.log10(step[0]))
    assert any(math.isclose(mant, m) for m in (1, 2, 2.5, 5))
    # Every tick a whole multiple of the step: 0.38, 2.12 or 6.75 never appear.
    assert np.allclose(t / step[0], np.round(t / step[0]), atol=1e-6)


def _dist(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a, float) - np.asarray(b, float)))


@pytest.mark.parametrize("model, thr", [("esdf", 1.0), ("iplanner", 0.5)])
def test_cost_below_the_threshold_gets_distinct_colours(model, thr):
    cost = np.linspace(0, 70, 200 * 200, dtype=np.float32).reshape(200, 200) ** 2 / 70
    sc = layer_scale(_map({"cost": cost}, model=model), "cost")
    assert sc.marks[0][0] == thr  # the threshold collision_cost() gives for this model
    c = sc.bgr(np.array([0.0, thr / 2, thr]))
    # 0, half the threshold and the threshold: clearly different colours (about a third of
    # the colour range for the band; the old linear 0..27 scale gave them 2 % of it).
    assert min(_dist(c[0], c[1]), _dist(c[1], c[2]), _dist(c[0], c[2])) > 40
    # A visible step at the threshold draws the collision contour.
    step = sc.bgr(np.array([thr * 0.999, thr * 1.001]))
    assert _dist(step[0], step[1]) > 15
    # Monotone: the colour fraction never decreases with the cost.
    f = sc.norm(np.linspace(0, sc.hi * 2, 1000))
    assert (np.diff(f) >= 0).all() and f[0] == 0 and f[-1] == pytest.approx(1)


def test_clip_marks_appear_only_beyond_the_shown_range():
    cost = np.zeros((100, 100), np.float32)
    cost[:, :50] = np.linspace(0, 27, 50)
    cost[0, 0] = 70.85  # one extreme cell, above the 99.5th percentile
    sc = layer_scale(_map({"cost": cost}), "cost")
    assert sc.hi == 30 and sc.clipped_high and sc.over_label == "> 30"
    cost[0, 0] = 29.0
    sc = layer_scale(_map({"cost": cost}), "cost")
    assert sc.hi == 30 and not sc.clipped_high and sc.over_label is None
    esdf = np.linspace(-0.58, 6.56, 100 * 100, dtype=np.float32).reshape(100, 100)
    sc = layer_scale(_map({"esdf": esdf}), "esdf")
    assert (sc.under_label, sc.over_label) == ("< -0.5", "> 3")
    assert (0.3, "radius") in sc.marks


def test_clip_mark_is_drawn_on_the_colour_bar():
    cost = np.tile(np.linspace(0, 27, 100, dtype=np.float32), (100, 1))
    clean = render_layer(_map({"cost": cost}), "cost", min_px=300)
    cost[0, 0] = 70.0
    clipped = render_layer(_map({"cost": cost}), "cost", min_px=300)
    assert clean.shape == clipped.shape
    # Besides the one changed cell (3 x 3 pixels), only the legend column differs: the
    # triangle and the "> 30 (max 70)" label.
    x0 = LEFT_PX + 300
    diff = np.abs(clean.astype(int) - clipped.astype(int)).sum(2)
    assert diff[:, x0:].sum() > 0
    assert (diff[TITLE_PX : TITLE_PX + 300, LEFT_PX:x0] > 0).sum() == 9


def test_height_range_ignores_unknown_and_obstacle_cells():
    h = np.tile(np.linspace(0.0, 0.05, 120, dtype=np.float32), (120, 1))
    occ = np.full((120, 120), FREE, np.int8)
    occ[:30] = UNKNOWN
    occ[-30:] = OBSTACLE
    h[occ != FREE] = 0.38  # what ground estimation leaves there
    cm = _map({"ground_height": h, "occupancy": occ})
    sc = layer_scale(cm, "height")
    assert sc.lo == 0.0 and 0.05 <= sc.hi <= 0.06 and not sc.clipped_high
    img = colorize(cm, "height", sc)[::-1].transpose(1, 0, 2)  # back to [ix, iy]
    assert (img[occ == UNKNOWN] == UNKNOWN_BGR).all()
    assert (img[occ == OBSTACLE] == OBSTACLE_BGR).all()
    assert ("unknown", UNKNOWN_BGR) in sc.swatches


def test_flat_height_is_one_value_not_five_equal_ticks():
    occ = np.full((50, 50), FREE, np.int8)
    cm = _map(
        {"ground_height": np.zeros((50, 50), np.float32), "occupancy": occ},
        model="iplanner",
        terrain="absolute",
    )
    sc = layer_scale(cm, "height")
    assert sc.constant == 0.0 and "absolute" in sc.note


def test_start_marker_visible_when_the_loop_closes():
    occ = np.full((200, 200), FREE, np.int8)
    cm = _map({"occupancy": occ})
    a = np.linspace(0, 2 * np.pi, 100)
    loop = np.column_stack([4 + 3 * np.cos(a), 3 + 3 * np.sin(a)])
    assert np.allclose(loop[0], loop[-1])
    img = render_layer(cm, "occupancy", trajectory=loop, min_px=400)
    n_start = int((img == START_BGR).all(2).sum())
    n_end = int((img == END_BGR).all(2).sum())
    assert n_start > 50 and n_end > 50  # both markers show


def test_crops_of_one_figure_share_one_scale():
    cost = np.random.default_rng(0).uniform(0, 3, (300, 200)).astype(np.float32)
    cm = _map({"cost": cost, "occupancy": np.zeros((300, 200), np.int8)})
    centres = [np.array([6.0, 3.0]), np.array([-0.9, -1.9]), np.array([30.0, 30.0])]
    crops = [crop_window(cm, c, 4.0) for c in centres]
    assert len({c.grid.shape for c in crops}) == 1
    imgs = [render_layer(c, "cost", max_px=340, min_px=340, limits=(0, 5)) for c in crops]
    assert len({i.shape for i in imgs}) == 1
    s = cell_scale(crops[0].grid.shape, 340, 340)
    assert len({View(c, s).px_per_m for c in crops}) == 1
    # Inside the map a crop holds the map's values at the same world points; off the map NaN.
    sub = crops[0]
    xy = np.array([[5.0, 2.5], [7.2, 4.1]])
    assert np.allclose(sub.lookup("cost", xy), cm.lookup("cost", xy))
    assert np.isnan(crops[2].layer("cost")).all()


def test_a_new_layer_is_one_table_entry(monkeypatch):
    slope = np.tile(np.linspace(0, 40, 80, dtype=np.float32), (60, 1))
    cm = _map({"slope_deg": slope, "occupancy": np.zeros((60, 80), np.int8)})
    monkeypatch.setitem(
        LAYER_STYLES, "slope", LayerStyle("slope_deg", "deg", range="fixed", limits=(0.0, 30.0))
    )
    sc = layer_scale(cm, "slope")
    assert sc.over_label == "> 30"
    panel = render_panel(cm, max_px=300)
    assert panel.shape[1] > 2 * 300  # occupancy and slope side by side


def test_pairs_are_spread_along_the_trajectory():
    from ipmap.dataset.render import spread_pairs

    t = np.linspace(0, 2 * np.pi, 301)
    traj = np.column_stack([5 * np.cos(t), 3 * np.sin(t), np.zeros_like(t)])
    start = np.repeat(np.arange(300), 5)
    goal_frame = np.minimum(start + np.tile([1, 6, 11, 16, 21], 300), 300)
    rows = spread_pairs(traj, start, traj[start], traj[goal_frame], 40)
    assert 0 < len(rows) <= 40
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(traj[:, :2], axis=0), axis=1))])
    chord = np.median(np.linalg.norm(traj[goal_frame, :2] - traj[start, :2], axis=1))
    # Evenly spaced starts, 1.5 median chords apart (less one frame's step either side).
    s = np.sort(arc[start[rows]])
    step = arc[1]
    assert (np.diff(s) >= 1.5 * chord - 2 * step).all()
    assert (np.diff(s) <= 1.5 * chord + 2 * step).all()
    assert len(rows) >= arc[-1] / (1.5 * chord) - 2
    # Samples sharing a start: the look-ahead drawn varies (a random one of the five).
    assert len(np.unique(goal_frame[rows] - start[rows])) > 1


def test_preview_rows_share_one_map_scale_and_width(demo_scene, tmp_path):
    pytest.importorskip("torch", reason="torch is optional (pip install 'ipmap[train]')")
    from types import SimpleNamespace

    from ipmap.config import ExportConfig
    from ipmap.dataset import export_dataset
    from ipmap.maps.build import MapConfig
    from ipmap.maps.cost_models import CostConfig
    from ipmap.pipeline import build_map
    from ipmap.train.config import TrainConfig
    from ipmap.train.data import PlannerDataset
    from ipmap.train.preview import _extent, _figure, _row, _sample

    build_map(demo_scene, tmp_path / "map", map_cfg=MapConfig(cost=CostConfig(resolution_m=0.1)))
    export_dataset(
        demo_scene, tmp_path / "map", tmp_path / "ds", cfg=ExportConfig(image_size=(45, 80))
    )
    ds = PlannerDataset(tmp_path / "ds", split=None, image_size=(45, 80))
    planner = SimpleNamespace(cfg=TrainConfig(collision_cost=1.0))
    # A short and a long path (0.5 m and 6 m ahead): the old previews drew each row at its
    # own scale and width.
    samples = []
    for i, length in ((0, 0.5), (len(ds) - 1, 6.0)):
        path = np.column_stack([np.linspace(0, length, 20), np.zeros(20), np.zeros(20)])
        samples.append(_sample(ds, i, ds[i], path, 0.1, 0.0, False))
    half = max(_extent(s)[1] for s in samples) + 2.0
    rows = [_row(planner, ds, s, half, (0.0, 30.0)) for s in samples]
    assert rows[0].shape == rows[1].shape
    assert half >= 2.0 + 6.0 / (2 * np.sqrt(2))  # the long path sets the square for both rows
    fig = _figure(planner, ds, samples)
    assert fig.shape == (2 * rows[0].shape[0], rows[0].shape[1], 3)


def test_cli_layer_choices_match_the_renderer():
    from cli.render import LAYER_CHOICES
    from ipmap.inspect.render import LAYERS

    assert tuple(LAYER_CHOICES) == tuple(LAYERS)


@pytest.mark.parametrize("dtype", [np.int8, np.uint8, np.bool_, np.int16, np.float32])
def test_layer_colours_are_the_masked_assignments(dtype):
    """colorize by look-up tables and OpenCV's masked copies: each cell the colour the plain
    numpy assignments give (class codes, codes of no class, NaN, unknown and obstacle cells
    on ground-only layers), for byte codes (one table look-up) and wider ones."""
    from ipmap.inspect.render import OFF_MAP_BGR, _to_image

    rng = np.random.default_rng(3)
    shape = (37, 23)  # odd sizes: no row or column lines up with anything
    occ = rng.choice([UNKNOWN, FREE, OBSTACLE, 5], size=shape).astype(dtype)
    height = rng.normal(0, 0.3, shape).astype(np.float32)
    height[rng.random(shape) < 0.1] = np.nan
    trav = rng.choice([0, 1, 2], size=shape).astype(np.uint8 if dtype == np.bool_ else dtype)
    cm = _map({"occupancy": occ, "ground_height": height, "traversable": trav})
    for layer in ("occupancy", "traversable", "height"):
        scale = layer_scale(cm, layer)
        style = scale.style
        arr = _to_image(cm.layer(style.key))
        want = np.empty((*arr.shape, 3), np.uint8)
        if style.classes is not None:
            want[:] = OFF_MAP_BGR
            for code, _, bgr in style.classes:
                want[arr == code] = bgr
        else:
            want[:] = scale.bgr(arr)
            want[~np.isfinite(arr)] = OFF_MAP_BGR
            o = _to_image(cm.layer("occupancy"))
            want[o == UNKNOWN] = UNKNOWN_BGR
            want[o == OBSTACLE] = OBSTACLE_BGR
        got = colorize(cm, layer, scale)
        assert got.dtype == np.uint8 and got.flags.c_contiguous
        assert np.array_equal(got, want), layer
