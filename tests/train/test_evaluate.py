"""Closed-loop evaluation: worlds (mesh, scene, boxes), shortest paths, episodes, SPL and the
``ipmap evaluate`` command (the last needs torch and skips without it)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ipmap.errors import IpmapError
from ipmap.sim.world import (
    Episode,
    FreeSpace,
    WorldConfig,
    box_footprint,
    load_world,
    path_length,
    sample_episodes,
)
from tests.support import assert_clean_error, run_cli

#: A 12 x 8 m room on a floor slab, with a wall across the middle that leaves a gap at the
#: bottom (y < -2.5), a low box (driven over) and an overhang (driven under).
ROOM = {
    "boxes": [
        [-6, -4, -0.2, 6, 4, 0.0],
        [-0.5, -2.5, 0.0, 0.5, 4.0, 2.0],
        [-4.5, 2.0, 0.0, -3.5, 3.0, 0.1],
        [2.0, 1.0, 1.2, 3.0, 2.0, 1.4],
    ]
}
WALL = np.array([[-0.5, -2.5, 0.0, 0.5, 4.0, 2.0]])


def write_json(path: Path, doc: object) -> Path:
    path.write_text(json.dumps(doc))
    return path


def room_mesh(path: Path, floor_z: float = 0.0, ceiling: bool = False) -> Path:
    """ROOM as one triangle mesh (boxes and a floor plane), lifted by ``floor_z``."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    for b in ROOM["boxes"][1:]:
        m = o3d.geometry.TriangleMesh.create_box(b[3] - b[0], b[4] - b[1], b[5] - b[2])
        m.translate((b[0], b[1], b[2] + floor_z))
        mesh += m
    for z in [floor_z, floor_z + 2.5] if ceiling else [floor_z]:
        v = np.array([[-6, -4, z], [6, -4, z], [-6, 4, z], [6, 4, z]], float)
        mesh += o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(v),
            o3d.utility.Vector3iVector(np.array([[0, 1, 2], [2, 1, 3]])),
        )
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return path


# worlds --------------------------------------------------------------------------------
def test_box_world_floor_slab_footprints_and_band(tmp_path):
    w = load_world(write_json(tmp_path / "room.json", ROOM), WorldConfig(resolution_m=0.05))
    assert w.kind == "boxes" and w.floor_z_m == 0.0 and w.info["floor_slab"]
    # Only the wall reaches into the 0.2-0.7 m band: the low box and the overhang do not.
    assert w.info["obstacle_boxes"] == 1
    res = w.grid.resolution_m
    assert w.blocked.sum() * res * res == pytest.approx(1.0 * 6.5, rel=0.02)
    assert w.ground.sum() * res * res == pytest.approx(12 * 8, rel=0.02)
    # Exact distances to the footprint.
    d = w.obstacle_distance(np.array([[2.0, 0.0], [0.0, -3.0], [1.5, -3.5], [0.0, 0.0]]))
    assert np.allclose(d, [1.5, 0.5, math.hypot(1.0, 1.0), -0.5])
    assert w.on_ground(np.array([[5.9, 3.9], [6.1, 0.0]])).tolist() == [True, False]
    # Depth rays see the floor slab's top.
    import open3d.core as o3c

    t = w.scene.cast_rays(o3c.Tensor(np.array([[3, 0, 1, 0, 0, -1]], np.float32)))["t_hit"]
    assert float(t.numpy()[0]) == pytest.approx(1.0)


def test_box_world_without_slab_stands_on_the_lowest_bottom(tmp_path):
    import open3d.core as o3c

    doc = {"boxes": [[0, 0, 1.0, 1, 1, 2.0], [3, 0, 1.0, 4, 4, 1.1]]}
    w = load_world(write_json(tmp_path / "b.json", doc))
    assert w.floor_z_m == 1.0 and not w.info["floor_slab"]
    t = w.scene.cast_rays(o3c.Tensor(np.array([[2, 2, 3, 0, 0, -1]], np.float32)))["t_hit"]
    assert float(t.numpy()[0]) == pytest.approx(2.0)  # the added ground plane
    assert w.info["obstacle_boxes"] == 1
    w2 = load_world(write_json(tmp_path / "c.json", doc | {"floor_z": 0.5}))
    # 0.5 m lower, the thin box floats into the 0.7-1.2 m band too.
    assert w2.floor_z_m == 0.5 and w2.info["obstacle_boxes"] == 2
    w3 = load_world(tmp_path / "c.json", WorldConfig(floor_z_m=1.0))  # the option wins
    assert w3.floor_z_m == 1.0


def test_scene_world_matches_the_synthetic_primitives(tmp_path):
    from ipmap.sim.synth import make_scene

    spec = make_scene(5)
    path = write_json(tmp_path / "scene.json", {"seed": 5, "frames": 0, "spec": spec.to_json()})
    for p in (path, tmp_path):  # the file, or the folder holding it
        w = load_world(p, WorldConfig(resolution_m=0.1))
        assert w.kind == "scene" and w.info["scene_seed"] == 5
    c = w.centres()
    assert np.array_equal(
        w.blocked, spec.footprint_distance(c.reshape(-1, 2)).reshape(w.grid.shape) < 0
    )
    xy = np.random.default_rng(0).uniform(-11, 11, (200, 2))
    assert np.allclose(w.obstacle_distance(xy), spec.footprint_distance(xy))


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_mesh_world_estimates_the_floor_and_rasterises_the_band(tmp_path, suffix):
    path = room_mesh(tmp_path / f"room{suffix}", floor_z=0.3, ceiling=True)
    w = load_world(path, WorldConfig(resolution_m=0.05))
    assert w.kind == "mesh"
    # The lowest large horizontal surface, not the ceiling of equal area.
    assert w.floor_z_m == pytest.approx(0.3, abs=0.01)
    truth = box_footprint(WALL, w.centres())
    # Exact away from the wall's outline (conservative by under one cell on it).
    far = np.abs(truth) > 0.06
    assert np.array_equal(w.blocked[far], truth[far] < 0)
    assert w.ground[np.abs(w.centres()).max(-1) < 3.9].all()
    assert not w.ground[(np.abs(w.centres()) > [6.1, 4.1]).any(-1)].any()
    # Given floor heights win over the estimate.
    assert load_world(path, WorldConfig(floor_z_m=0.3, resolution_m=0.1)).floor_z_m == 0.3


@pytest.mark.parametrize(
    "content, fragments",
    [
        ("{not json", ("bad.json", "not valid JSON")),
        ('{"boxes": [[0, 0, 0, 1, 1]]}', ("bad.json", "boxes[0]", "6 finite numbers")),
        ('{"boxes": [[0, 0, 0, 1, -1, 1]]}', ("bad.json", "boxes[0]", "min < max")),
        ('{"boxes": []}', ("bad.json", "empty")),
        ("[1, 2]", ("bad.json", 'expected {"boxes"')),
        ('{"spec": {"boxes": 3}}', ("bad.json", "not an ipmap.sim.synth scene")),
    ],
)
def test_bad_world_files_raise_one_line_errors(tmp_path, content, fragments):
    (tmp_path / "bad.json").write_text(content)
    with pytest.raises(IpmapError) as exc:
        load_world(tmp_path / "bad.json")
    msg = str(exc.value)
    assert "\n" not in msg
    for f in fragments:
        assert f in msg, msg


def test_bad_world_kinds(tmp_path):
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nend_header\n")
    (tmp_path / "w.txt").write_text("x")
    for p, frag in (
        (tmp_path / "missing.json", "no such world file"),
        (tmp_path / "empty.ply", "no triangles"),
        (tmp_path / "w.txt", "unknown world format"),
        (tmp_path, "scene.json"),
    ):
        with pytest.raises(IpmapError, match=frag):
            load_world(p)


# shortest paths and episodes -------------------------------------------------------------
def corner_route(a, b, r: float) -> float:
    """Exact shortest length from a to b around the wall's bottom end for radius r: the
    tangents to the circles of radius r about both corners and the segment between them."""
    c1, c2 = np.array([-0.5, -2.5]), np.array([0.5, -2.5])

    def tangent_and_angle(p, c):
        d = np.linalg.norm(p - c)
        return math.sqrt(d * d - r * r), math.acos(r / d)

    ta, aa = tangent_and_angle(np.asarray(a, float), c1)
    tb, ab = tangent_and_angle(np.asarray(b, float), c2)
    # Angle swept on each circle between the tangent point and the bottom of the circle.
    va, vb = np.asarray(a, float) - c1, np.asarray(b, float) - c2
    arc_a = (-math.pi / 2 - math.atan2(va[1], va[0])) % (2 * math.pi) - aa
    arc_b = (math.atan2(vb[1], vb[0]) + math.pi / 2) % (2 * math.pi) - ab
    return ta + tb + 1.0 + r * (arc_a + arc_b)


def room_episode(space: FreeSpace, start, goal) -> Episode:
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    tree = space.tree(space.snap(goal))
    return Episode(
        0, start, math.atan2(*(goal - start)[::-1]), goal, tree.path(start, goal), True, tree
    )


def test_shortest_path_goes_around_the_wall(tmp_path):
    w = load_world(write_json(tmp_path / "room.json", ROOM), WorldConfig(resolution_m=0.05))
    space = FreeSpace(w, 0.3, margin_m=0.05)
    ep = room_episode(space, (-3.0, 0.0), (3.0, 0.0))
    truth = corner_route((-3.0, 0.0), (3.0, 0.0), 0.35)
    assert truth == pytest.approx(ep.shortest_length_m, rel=0.02)
    assert (w.obstacle_distance(ep.shortest) >= 0.3).all()


def test_episode_sampling_is_deterministic_and_respects_the_rules(tmp_path):
    w = load_world(write_json(tmp_path / "room.json", ROOM), WorldConfig(resolution_m=0.1))
    space = FreeSpace(w, 0.3)
    a = sample_episodes(space, 8, 3, (3.0, 9.0), require_obstacle=True)
    b = sample_episodes(space, 8, 3, (3.0, 9.0), require_obstacle=True)
    c = sample_episodes(space, 8, 4, (3.0, 9.0), require_obstacle=True)
    assert [e.start.tolist() + e.goal.tolist() for e in a] == [
        e.start.tolist() + e.goal.tolist() for e in b
    ]
    assert [e.start.tolist() for e in a] != [e.start.tolist() for e in c]
    for e in a:
        assert 3.0 <= np.linalg.norm(e.goal - e.start) <= 9.0
        assert e.straight_line_blocked
        # The wall is the only obstacle in the band: each line passes within r of it.
        t = np.linspace(0, 1, 400)[:, None]
        assert box_footprint(WALL, e.start + t * (e.goal - e.start)).min() < 0.3
        assert (w.obstacle_distance(e.shortest) >= 0.3).all()
        assert e.shortest_length_m >= np.linalg.norm(e.goal - e.start)
    with pytest.raises(IpmapError, match="episodes could be placed"):
        sample_episodes(space, 2, 0, (30.0, 40.0))


def test_tour_weaves_through_the_free_space_deterministically(tmp_path):
    from ipmap.sim.world import tour

    w = load_world(write_json(tmp_path / "room.json", ROOM), WorldConfig(resolution_m=0.1))
    space = FreeSpace(w, 0.3, margin_m=0.1)
    a, b, c = tour(space, 40.0, 1), tour(space, 40.0, 1), tour(space, 40.0, 2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert path_length(a) >= 40.0
    t = np.linspace(0, 1, 50)[None, :, None]
    pts = (a[:-1, None] + t * (a[1:] - a[:-1])[:, None]).reshape(-1, 2)
    assert (w.obstacle_distance(pts) >= 0.3).all() and w.on_ground(pts).all()
    # Only the gap at y < -2.5 joins the room's halves: a tour crossing the wall uses it.
    crossing = np.flatnonzero(np.sign(pts[1:, 0]) != np.sign(pts[:-1, 0]))
    assert len(crossing) and (pts[crossing, 1] < -2.5).all()
    with pytest.raises(IpmapError, match="no 1000 m tour"):
        tour(space, 1000.0, 0, leg_m=(50.0, 60.0), max_tries=50)


# closed loop without a network ---------------------------------------------------------
def test_straight_line_collides_and_the_oracle_succeeds(tmp_path):
    from ipmap.train.evaluate import EvalConfig, Oracle, StraightLine, run_episode, spl

    w = load_world(write_json(tmp_path / "room.json", ROOM), WorldConfig(resolution_m=0.05))
    space = FreeSpace(w, 0.3)
    ep = room_episode(space, (-3.0, 0.0), (3.0, 0.0))
    cfg = EvalConfig()
    line = run_episode(w, ep, StraightLine(), cfg, 0.3)
    assert line.result == "collision"
    assert line.path_length_m == pytest.approx(3.0 - 0.5 - 0.3, abs=0.03)  # wall at x=-0.5
    assert line.steps == 5
    oracle = run_episode(w, ep, Oracle(), cfg, 0.3)
    assert oracle.result == "success"
    assert np.linalg.norm(oracle.driven[-1] - ep.goal) <= cfg.goal_tolerance_m + 1e-9
    assert (w.obstacle_distance(oracle.driven) >= 0.3).all()
    # It follows the shortest path, up to the goal tolerance at its end.
    assert oracle.path_length_m == pytest.approx(ep.shortest_length_m - 0.5, abs=0.1)
    assert spl([True], [ep.shortest_length_m], [oracle.path_length_m]) == 1.0


class Detour:
    """A hand-made planner: up 3 m, across, down to the goal (it knows the base moves
    0.5 m along each plan)."""

    name = "detour"

    def __init__(self):
        self.calls = 0

    def plan(self, xy, yaw, ep, rng):
        route = np.array([ep.start, ep.start + [0, 3], ep.goal + [0, 3], ep.goal])
        done = 0.5 * self.calls
        self.calls += 1
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
        return np.vstack([xy, route[np.searchsorted(s, done + 1e-9) :]]), None


def test_spl_of_a_hand_made_episode(tmp_path):
    from ipmap.train.evaluate import EvalConfig, run_episode, spl, totals

    doc = {"boxes": [[-10, -10, -0.1, 10, 10, 0.0]]}  # an empty floor
    w = load_world(write_json(tmp_path / "floor.json", doc), WorldConfig(resolution_m=0.1))
    space = FreeSpace(w, 0.3)
    ep = room_episode(space, (0.0, 0.0), (4.0, 0.0))
    assert ep.shortest_length_m == pytest.approx(4.0)
    out = run_episode(w, ep, Detour(), EvalConfig(replan_distance_m=0.5), 0.3)
    assert out.result == "success"
    assert out.path_length_m == pytest.approx(3 + 4 + 2.5, abs=1e-6)  # stops 0.5 m short
    assert out.steps == 19  # ceil(9.5 / 0.5)
    assert spl([True], [4.0], [out.path_length_m]) == pytest.approx(4 / 9.5)
    rows = [
        {"result": "success", "shortest_length_m": 4.0, "path_length_m": 9.5, "steps": 19},
        {"result": "collision", "shortest_length_m": 5.0, "path_length_m": 1.0, "steps": 2},
        {"result": "success", "shortest_length_m": 6.0, "path_length_m": 5.6, "steps": 12},
        {"result": "timeout", "shortest_length_m": 6.0, "path_length_m": 50.0, "steps": 100},
    ]
    t = totals(rows)
    assert t["spl"] == pytest.approx((4 / 9.5 + 0 + 1 + 0) / 4, abs=1e-4)
    assert (t["success_rate"], t["collision_rate"], t["timeout_rate"]) == (0.5, 0.25, 0.25)


def test_advance_moves_exactly_the_replan_distance():
    from ipmap.train.evaluate import advance

    p = advance(np.array([[0.0, 0.0], [0.3, 0.0], [0.3, 0.0], [0.3, 1.0]]), 0.5)
    assert np.allclose(p[-1], [0.3, 0.2]) and path_length(p) == pytest.approx(0.5)
    assert np.allclose(advance(np.array([[0.0, 0.0], [0.1, 0.0]]), 0.5)[-1], [0.1, 0.0])
    assert len(advance(np.array([[1.0, 1.0]]), 0.5)) == 1


# the command (torch) ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def runs(demo_scene, tmp_path_factory) -> dict:
    """Two briefly trained runs on a small dataset: bev input, and depth with the goal
    channel."""
    pytest.importorskip("torch", reason="torch is optional (pip install 'ipmap[train]')")
    from ipmap.config import ExportConfig
    from ipmap.dataset import export_dataset
    from ipmap.maps.build import MapConfig
    from ipmap.maps.cost_models import CostConfig
    from ipmap.pipeline import build_map
    from ipmap.train.config import TrainConfig
    from ipmap.train.loop import train

    root = tmp_path_factory.mktemp("eval")
    build_map(demo_scene, root / "map", map_cfg=MapConfig(cost=CostConfig(resolution_m=0.1)))
    export_dataset(
        demo_scene,
        root / "map",
        root / "ds",
        cfg=ExportConfig(segment_frames=5, goals="costmap", image_size=(45, 80)),
    )
    base = dict(
        image_size=(32, 48),
        encoder_width=8,
        batch_size=8,
        workers=0,
        epochs=1,
        max_steps=2,
        preview_samples=0,
    )
    out = {}
    for name, extra in (
        ("bev", {"input": "bev", "bev_forward_m": 4.8, "bev_lateral_m": 4.8}),
        ("depth", {"goal_channel": True}),
    ):
        train(root / "ds", root / name, TrainConfig(**base, **extra), log=None)
        out[name] = root / name
    return out


@pytest.mark.slow
def test_evaluate_is_deterministic_and_writes_its_outputs(runs, tmp_path):
    from ipmap.train.evaluate import EvalConfig, evaluate_run

    world = write_json(tmp_path / "room.json", ROOM)
    cfg = EvalConfig(
        episodes=3,
        seed=1,
        max_steps=6,
        resolution_m=0.1,
        figures=1,
        distance_m=(3.0, 9.0),
        depth_noise=0.01,
        dropout=0.05,
    )
    a = evaluate_run(runs["bev"], world, tmp_path / "a", cfg)
    b = evaluate_run(runs["bev"], world, tmp_path / "b", cfg)
    ja, jb = ((tmp_path / d / "eval.json").read_text() for d in "ab")
    assert ja == jb
    doc = json.loads(ja)
    assert doc["kind"] == "ipmap-evaluate" and doc["ipmap_version"]
    assert doc["config"]["seed"] == 1 and doc["world"]["kind"] == "boxes"
    assert set(doc["totals"]) == {"planner", "straight", "oracle"}
    assert len(doc["episodes"]) == 3
    for e in doc["episodes"]:
        assert set(e) >= {"start", "goal", "shortest_length_m", "planners"}
        for r in e["planners"].values():
            assert set(r) == {"result", "path_length_m", "steps", "spl"}
            assert r["steps"] <= 6
    assert a["timing"]["planner_steps"] > 0 and b["totals"] == a["totals"]
    names = sorted(p.name for p in (tmp_path / "a").iterdir() if p.name != ".ipmap-owned.json")
    assert names == ["episode_000.png", "episodes.png", "eval.json", "timing.json"]
    c = evaluate_run(
        runs["bev"],
        world,
        tmp_path / "a",
        EvalConfig(
            episodes=3, seed=2, max_steps=6, resolution_m=0.1, figures=0, distance_m=(3.0, 9.0)
        ),
    )
    assert c["rows"][0]["start"] != a["rows"][0]["start"]  # replaced an earlier evaluation
    assert not (tmp_path / "a" / "episode_000.png").exists()


@pytest.mark.parametrize("kind", ["mesh", "scene", "boxes"])
def test_cli_evaluates_in_every_kind_of_world(runs, tmp_path, kind):
    from ipmap.sim.synth import make_scene

    if kind == "mesh":
        world = room_mesh(tmp_path / "room.ply")
    elif kind == "scene":
        world = write_json(tmp_path / "scene.json", {"spec": make_scene(7).to_json()})
    else:
        world = write_json(tmp_path / "room.json", ROOM)
    run = runs["depth" if kind == "scene" else "bev"]
    r = run_cli(
        "evaluate",
        run,
        "--world",
        world,
        "-o",
        tmp_path / "ev",
        "--episodes",
        "2",
        "--max-steps",
        "4",
        "--resolution",
        "0.1",
        "--figures",
        "1",
        "--require-obstacle",
        "--distance",
        "3,9",
        "--json",
    )
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert s["episodes"] == 2
    doc = json.loads((tmp_path / "ev" / "eval.json").read_text())
    assert doc["world"]["kind"] == kind
    # Every straight line is blocked; the oracle reaches or is still on its way.
    assert doc["totals"]["straight"]["success_rate"] == 0.0
    assert doc["totals"]["oracle"]["collision_rate"] == 0.0


def test_cli_errors_are_one_line(runs, tmp_path):
    world = write_json(tmp_path / "room.json", ROOM)
    (tmp_path / "bad.json").write_text('{"boxes": [[0, 0, 0, 1, 1, "x"]]}')
    r = run_cli("evaluate", runs["bev"], "--world", tmp_path / "bad.json", "-o", tmp_path / "o")
    assert_clean_error(r, "bad.json", "boxes[0]")
    r = run_cli("evaluate", runs["bev"], "--world", tmp_path / "nope.ply", "-o", tmp_path / "o")
    assert_clean_error(r, "nope.ply", "no such world file")
    r = run_cli("evaluate", tmp_path, "--world", world, "-o", tmp_path / "o")
    assert_clean_error(r, "not a training run")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    r = run_cli("evaluate", runs["bev"], "--world", world, "-o", mine)
    assert_clean_error(r, "mine", "not an ipmap evaluation")
    assert (mine / "notes.txt").read_text() == "keep"
    r = run_cli(
        "evaluate", runs["bev"], "--world", world, "-o", tmp_path / "o", "--dataset", tmp_path
    )
    assert_clean_error(r, "give --dataset")
    assert not (tmp_path / "o").exists()


def test_the_planner_sees_what_it_was_trained_on(runs, demo_scene):
    """Depth rendered in the scene at a training sample's camera pose is the sample's own
    image (the export's resizing reproduced pixel for pixel), and so is the base pose."""
    from ipmap.train.data import PlannerDataset
    from ipmap.train.evaluate import EvalConfig, TrainedPlanner, base_pose, load_run

    planner, tcfg, rc = load_run(runs["depth"])
    assert rc.source_camera is not None and rc.source_camera.width == 640
    assert rc.base_height_m == pytest.approx(0.5, abs=1e-3)
    world = load_world(demo_scene, WorldConfig(resolution_m=0.1))
    tp = TrainedPlanner(planner, tcfg, rc, world, EvalConfig())
    ds = PlannerDataset(Path(rc.dataset), None, tcfg.image_size, tcfg.max_depth_m)
    for i in (0, len(ds) // 2, len(ds) - 1):
        item = ds[i]
        T_wb = item["T_world_base"].numpy().astype(np.float64)
        yaw = math.atan2(T_wb[1, 0], T_wb[0, 0])
        assert np.allclose(base_pose(world, T_wb[:2, 3], yaw, rc.base_height_m), T_wb, atol=2e-3)
        d = tp.depth(item["T_world_cam"].numpy().astype(np.float64), np.random.default_rng(0))
        ref = item["depth"][0].numpy()
        assert d.shape == ref.shape == tuple(tcfg.image_size)
        # Ray-casting edges may flip a pixel between two surfaces.
        assert (np.abs(d - ref) <= 0.0015).mean() > 0.98


def test_episode_figures_draw_world_points_where_the_map_shows_them():
    """The figures' world -> pixel mapping agrees with the rendered map (margins included)."""
    from ipmap.inspect.render import OBSTACLE_BGR
    from ipmap.maps.costmap import FREE, OBSTACLE, CostMap, Grid2D
    from ipmap.train.evaluate import _map_view

    occ = np.full((80, 60), FREE, np.int8)
    occ[50:53, 10:13] = OBSTACLE
    cm = CostMap(Grid2D(np.array([-2.0, 1.0]), 0.1, occ.shape), {"occupancy": occ})
    img, px = _map_view(cm, 700, 400)
    u, v = px(np.array([-2.0 + 51 * 0.1, 1.0 + 11 * 0.1]))
    assert tuple(int(c) for c in img[v, u]) == tuple(OBSTACLE_BGR)
    u, v = px(np.array([-2.0 + 20 * 0.1, 1.0 + 40 * 0.1]))
    assert tuple(int(c) for c in img[v, u]) != tuple(OBSTACLE_BGR)


def test_the_example_box_world_loads():
    from ipmap.sim.world import load_world

    w = load_world(Path(__file__).resolve().parents[2] / "examples" / "boxes.json")
    assert w.floor_z_m == 0.0
    assert 0.02 < float(np.mean(w.blocked)) < 0.5  # the four boxes above the floor slab
