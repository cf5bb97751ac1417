"""The optional trainer: spline, cost sampling, a tiny end-to-end run, checkpoints."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is optional (pip install 'ipmap[train]')")

from ipmap.config import ExportConfig  # noqa: E402
from ipmap.dataset import export_dataset  # noqa: E402
from ipmap.errors import ConfigError  # noqa: E402
from ipmap.train.config import TrainConfig  # noqa: E402
from tests.support import ROOT, assert_clean_error, run_cli, tiny_train_args  # noqa: E402

TINY = TrainConfig(
    image_size=(32, 48),
    encoder_width=8,
    batch_size=8,
    lr=1e-3,
    workers=0,
    epochs=2,
    max_steps=6,
    preview_samples=2,
)


@pytest.fixture(scope="module")
def train_dataset(demo_scene, tmp_path_factory) -> Path:
    from ipmap.maps.build import MapConfig
    from ipmap.maps.cost_models import CostConfig
    from ipmap.pipeline import build_map

    root = tmp_path_factory.mktemp("train")
    build_map(demo_scene, root / "map", map_cfg=MapConfig(cost=CostConfig(resolution_m=0.1)))
    export_dataset(
        demo_scene,
        root / "map",
        root / "ds",
        cfg=ExportConfig(segment_frames=5, goals="costmap", image_size=(45, 80)),
    )
    return root / "ds"


def test_spline_passes_through_key_points_and_is_differentiable():
    from ipmap.train.spline import Spline, spline_basis

    B = spline_basis(4, 5)
    assert B.shape == (21, 5)
    assert np.allclose(B[::5], np.eye(5))  # the path passes exactly through the controls
    spline = Spline(4, 5)
    kp = torch.randn(2, 4, 3, dtype=torch.float64, requires_grad=True)
    path = spline(kp)
    assert torch.allclose(path[:, 0], torch.zeros(2, 3, dtype=torch.float64))
    assert torch.allclose(path[:, 5::5], kp)
    assert torch.autograd.gradcheck(lambda k: spline(k), (kp,))
    # Natural spline of collinear, evenly spaced points is the straight line itself.
    line = torch.linspace(0.25, 1, 4, dtype=torch.float64)[None, :, None] * torch.tensor(
        [[[4.0, 2.0, 0.0]]], dtype=torch.float64
    )
    p = spline(line)[0]
    t = torch.linspace(0, 1, 21, dtype=torch.float64)[:, None]
    assert torch.allclose(p, t * torch.tensor([4.0, 2.0, 0.0], dtype=torch.float64), atol=1e-12)


def test_cost_sampling_matches_the_map_and_gradients_point_downhill(train_dataset):
    from ipmap.dataset import DatasetReader
    from ipmap.train.cost import CostField

    cm = DatasetReader(train_dataset, split=None).cost_map(0)
    field = CostField(cm, torch.device("cpu"))
    rng = np.random.default_rng(0)
    lo = cm.grid.origin_xy + 1.0
    hi = cm.grid.origin_xy + np.array(cm.grid.shape) * cm.grid.resolution_m - 1.0
    xy = rng.uniform(lo, hi, size=(500, 2))
    got = field.sample(torch.tensor(xy, dtype=torch.float32)).numpy()
    assert np.allclose(got, cm.sample("cost", xy), atol=1e-4)
    # Near obstacles: a small step against the gradient lowers the cost.
    pts = xy[(cm.sample("cost", xy) > 0.3) & (cm.sample("cost", xy) < 5)][:50]
    assert len(pts) > 5
    t = torch.tensor(pts, dtype=torch.float32, requires_grad=True)
    c = field.sample(t)
    c.sum().backward()
    g = t.grad.numpy()
    step = pts - 0.02 * g / (np.linalg.norm(g, axis=1, keepdims=True) + 1e-9)
    assert (cm.sample("cost", step) < cm.sample("cost", pts)).mean() > 0.9


def test_descent_cost_rises_with_the_depth_into_a_solid_block():
    """A 2 m block whose inside is unobserved (flat cost 5, peaks at its walls): the map's
    cost gives a point in the middle no gradient; the descent cost rises linearly with the
    depth into the collision region, and its gradient points out the shortest way."""
    from ipmap.maps.costmap import CostMap, Grid2D
    from ipmap.train.cost import CostField, descent_cost

    res = 0.1
    grid = Grid2D(np.array([0.05, 0.05]), res, (60, 60))  # cell centres 0.05 ... 5.95
    cost = np.zeros((60, 60), np.float32)
    cost[20:40, 20:40] = 5.0  # unobserved inside
    cost[20:40, [20, 39]] = 12.0  # observed walls
    cost[[20, 39], 20:40] = 12.0
    out = descent_cost(cost, res, slope=20.0, collision_cost=1.0)
    assert np.array_equal(out[cost < 1], cost[cost < 1])  # free space untouched
    # Cell (20 + k, 30): k + 1 cells from the free cell (19, 30), minus half a cell.
    k = np.arange(10)
    assert np.allclose(out[20 + k, 30], 1.0 + 20.0 * (k + 0.5) * res, atol=1e-5)
    cm = CostMap(grid, {"cost": cost})
    # (2.55, 3.05): 0.55 m into the block from its side at x = 2.0, deeper from the others.
    pt = torch.tensor([[2.55, 3.05]], requires_grad=True)
    CostField(cm, "cpu").sample(pt).sum().backward()
    assert torch.allclose(pt.grad, torch.zeros(1, 2))  # flat: no way out
    pt.grad = None
    CostField(cm, "cpu", descent_slope=20.0).sample(pt).sum().backward()
    g = pt.grad[0].numpy()
    assert g[0] > 15 and abs(g[1]) < 1e-3  # downhill is -x, towards the nearest side


def test_descent_slope_option_is_checked_and_recorded(train_dataset, tmp_path):
    with pytest.raises(ConfigError, match="descent_slope"):
        replace(TINY, descent_slope=-1.0).validate()
    r = run_cli(
        "train", train_dataset, "-o", tmp_path / "bad", "--descent-slope", "nan", "--max-steps", "1"
    )
    assert_clean_error(r, "--descent-slope")
    run = tmp_path / "run"
    r = run_cli(
        "train",
        train_dataset,
        "-o",
        run,
        *tiny_train_args(batch_size=8, max_steps=2),
        "--descent-slope",
        "20",
    )
    assert r.exit_code == 0, r.output
    assert json.loads((run / "config.json").read_text())["train_config"]["descent_slope"] == 20


@pytest.mark.slow
def test_loss_decreases_when_fitting_a_batch(train_dataset):
    from torch.utils.data import DataLoader

    from ipmap.train.cost import CostField
    from ipmap.train.data import PlannerDataset
    from ipmap.train.loop import Planner

    torch.manual_seed(0)
    ds = PlannerDataset(train_dataset, "train", (32, 48))
    cfg = replace(TINY, collision_cost=1.0)
    planner = Planner(cfg, torch.device("cpu"), [CostField(ds.reader.cost_map(0), "cpu")])
    batch = next(iter(DataLoader(ds, batch_size=16, shuffle=False)))
    opt = torch.optim.AdamW(planner.net.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        _, _, c = planner.run(batch)
        loss = c.total.mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5]), losses


@pytest.mark.parametrize("net_input", ["depth", "bev"])
def test_mirrored_input_gives_the_mirrored_path(train_dataset, net_input):
    from torch.utils.data import DataLoader

    from ipmap.train.cost import CostField
    from ipmap.train.data import PlannerDataset
    from ipmap.train.loop import Planner

    torch.manual_seed(0)
    cfg = replace(TINY, collision_cost=1.0, input=net_input)
    ds = PlannerDataset(train_dataset, "train", (32, 48), bev=cfg.bev_grid())
    planner = Planner(cfg, torch.device("cpu"), [CostField(ds.reader.cost_map(0), "cpu")])
    planner.net.eval()
    batch = next(iter(DataLoader(ds, batch_size=6, shuffle=False)))
    image = "bev" if net_input == "bev" else "depth"
    mirrored = dict(
        batch, **{image: batch[image].flip(-1)}, goal=batch["goal"] * torch.tensor([1.0, -1.0, 1.0])
    )
    mask = torch.tensor([True, False, True, False, True, True])
    with torch.no_grad():
        plain, _, _ = planner.run(batch)
        # Mirroring the mirrored samples back: the network sees the original input, and the
        # path comes out mirrored, i.e. the plain path with y negated.
        both = {
            k: torch.where(mask.view(-1, *[1] * (v.dim() - 1)), mirrored[k], v)
            if k in (image, "goal")
            else v
            for k, v in batch.items()
        }
        path, _, _ = planner.run(both, mask)
    expect = torch.where(mask[:, None, None], plain * torch.tensor([1.0, -1.0, 1.0]), plain)
    assert torch.allclose(path, expect, atol=1e-5)
    assert not torch.allclose(plain[mask][..., 1], 0 * plain[mask][..., 1], atol=1e-3)


def test_straight_line_costs_from_the_index_match_the_scored_lines(train_dataset):
    from torch.utils.data import DataLoader

    from ipmap.train.cost import CostField
    from ipmap.train.data import PlannerDataset
    from ipmap.train.loop import straight_line_cost
    from ipmap.train.loss import path_cost

    ds = PlannerDataset(train_dataset, "train", (32, 48))
    cfg = replace(TINY, collision_cost=1.0)
    fields = [CostField(ds.reader.cost_map(0), "cpu")]
    fast = straight_line_cost(ds, fields, cfg)
    batch = next(iter(DataLoader(ds, batch_size=len(ds), shuffle=False)))
    n = cfg.keypoints * cfg.points_per_segment + 1
    line = torch.linspace(0, 1, n)[None, :, None] * batch["goal"][:, None, :]
    ref = path_cost(
        line,
        torch.full((len(ds),), 0.5),
        batch["goal"],
        batch["T_world_base"],
        batch["env_id"],
        fields,
        cfg,
    ).obstacle
    assert torch.allclose(fast, ref, rtol=1e-5, atol=1e-5)
    assert 0 < int((fast > 0).sum()) < len(ds)  # some lines cross cost, not all


def test_goal_angle_channel_is_zero_where_the_goal_projects(train_dataset):
    from ipmap.train.data import PlannerDataset

    ds = PlannerDataset(train_dataset, "train", (45, 80), goal_channel=True)
    env = ds.reader.envs[0]
    cam = env.camera.with_size(80, 45)
    checked = 0
    for i in range(0, len(ds), 7):
        item, s = ds[i], ds.reader[i]
        # A point far along the goal's horizontal direction (no parallax from the camera's
        # offset on the robot): its pixel's ray has angle 0 to the goal direction.
        far = np.array([s.goal[0], s.goal[1], 0.0]) / np.linalg.norm(s.goal[:2]) * 1e4
        p = np.linalg.inv(s.T_world_cam) @ s.T_world_base @ np.append(far, 1.0)
        u, v = cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy
        if p[2] <= 0 or not 2 <= u <= 77 or not 0 <= round(v) < 45:
            continue
        row = item["goal_angle"][0, round(v)].numpy()
        crossing = np.flatnonzero(np.diff(np.sign(row)) != 0)
        assert len(crossing) == 1 and abs(crossing[0] + 0.5 - u) <= 0.6, (i, u, row)
        checked += 1
    assert checked >= 5


def test_bev_counts_points_where_they_are_and_mirrors_with_y():
    """A level camera 0.5 m above the base origin, facing a wall 3 m ahead: every point
    lands in the wall's row, in the height band of its own height, and a mirrored depth
    image with a mirrored goal gives the mirrored grid."""
    from ipmap.geometry.camera import Camera
    from ipmap.train.bev import BevGrid, bev_image

    grid = BevGrid(cell_m=0.25, forward_m=6.0, lateral_m=8.0)
    cam = Camera(40, 30, 20.0, 20.0, 19.5, 14.5, 1.0)
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # optical z fwd, x right, y down
    T_base_cam[2, 3] = 0.5
    depth = np.full((30, 40), 3.0, np.float32)
    depth[:, :5] = 0.0  # no return: no point
    goal = np.array([4.0, 1.0, 0.0])
    bev = bev_image(grid, depth, cam, T_base_cam, goal)
    h, w = grid.shape
    assert bev.shape == (grid.channels, h, w) == (15, 24, 32)
    counts = np.expm1(bev[:-1])
    rx, ry = cam.ray_grid()
    y = -rx[:, 5:] * 3.0
    z = 0.5 - ry[:, 5:] * 3.0
    inside = (np.abs(y) < 4.0) & (z >= grid.band_edges_m[0]) & (z < grid.band_edges_m[-1])
    assert 0 < inside.sum() < inside.size  # some points fall outside the grid's bands
    assert np.isclose(counts.sum(), inside.sum(), atol=1e-3)
    assert np.isclose(counts[:, 12].sum(), counts.sum(), atol=1e-3)  # x = 3 m: row 12
    band = np.searchsorted(grid.band_edges_m, z[inside], side="right") - 1
    np.testing.assert_allclose(
        counts.sum(axis=(1, 2)), np.bincount(band, minlength=14)[:14], atol=1e-3
    )
    # The goal line channel peaks on the segment and fades away from it.
    line = bev[-1]
    assert line[int(2.0 / 0.25), int((0.5 + 4.0) / 0.25)] > 0.9
    assert line[int(2.0 / 0.25), int((-1.5 + 4.0) / 0.25)] < 0.01
    mirrored = bev_image(grid, depth[:, ::-1].copy(), cam, T_base_cam, goal * [1, -1, 1])
    np.testing.assert_allclose(mirrored, bev[:, :, ::-1], atol=1e-5)


def test_lr_schedule_warms_up_and_decays_to_the_floor():
    from ipmap.train.loop import lr_factor

    cfg = replace(TINY, lr_schedule="cosine", warmup_steps=10, lr_min_ratio=0.1)
    assert lr_factor(cfg, 0, 0.0) == pytest.approx(0.1)
    assert lr_factor(cfg, 9, 0.0) == pytest.approx(1.0)
    assert lr_factor(cfg, 50, 0.5) == pytest.approx(0.55)
    assert lr_factor(cfg, 99, 1.0) == pytest.approx(0.1)
    assert lr_factor(replace(TINY), 5, 0.7) == 1.0


@pytest.mark.slow
def test_tiny_run_writes_checkpoints_metrics_previews_and_reloads(train_dataset, tmp_path):
    from ipmap.train.loop import load_checkpoint, load_planner, train
    from ipmap.train.preview import draw_prediction

    run = tmp_path / "run"
    cfg = replace(
        TINY, mirror=True, lr_schedule="cosine", warmup_steps=2, hard_weight=3.0, goal_channel=True
    )
    summary = train(train_dataset, run, cfg, log=None)
    assert summary["steps"] == 6
    for name in ("best.pt", "last.pt", "config.json", "metrics.jsonl"):
        assert (run / name).is_file(), name
    rec = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert rec[-1]["step"] == 6
    assert {"total", "obstacle", "goal", "motion", "fear"} <= set(rec[0]["train"])
    assert {"fear_accuracy", "collision_fraction"} <= set(rec[0]["val"])
    assert list((run / "previews").glob("epoch_*.png"))
    state = load_checkpoint(run / "last.pt", torch.device("cpu"))  # weights_only=True inside
    assert isinstance(state["model"], dict)
    p1, ds, _ = load_planner(run, train_dataset, "last")
    p2, _, _ = load_planner(run, train_dataset, "last")
    batch = {k: v[None] for k, v in ds[0].items()}
    with torch.no_grad():
        a, fa, _ = p1.run(batch)
        b, fb, _ = p2.run(batch)
    assert torch.equal(a, b) and torch.equal(fa, fb)
    assert draw_prediction(p1, ds, 0).ndim == 3
    # Resume continues the step count and appends to the metrics.
    with pytest.raises(ConfigError, match="goal_channel"):
        train(train_dataset, run, replace(TINY, resume=True, max_steps=9), log=None)
    more = train(train_dataset, run, replace(cfg, resume=True, max_steps=9), log=None)
    assert more["steps"] == 9
    assert len((run / "metrics.jsonl").read_text().splitlines()) == len(rec) + 1


def test_bev_run_reloads_and_predicts(train_dataset, tmp_path):
    """--input bev end to end: trains, reloads with the same grid, and draws a prediction;
    resuming with another grid is refused."""
    from ipmap.train.loop import load_planner, train
    from ipmap.train.preview import draw_prediction

    run = tmp_path / "bev"
    cfg = replace(TINY, input="bev", bev_cell_m=0.4, max_steps=3, epochs=1, mirror=True)
    assert train(train_dataset, run, cfg, log=None)["steps"] == 3
    planner, ds, loaded = load_planner(run, train_dataset, "last")
    assert loaded.input == "bev" and ds[0]["bev"].shape == (15, 24, 24)
    batch = {k: v[None] for k, v in ds[0].items()}
    with torch.no_grad():
        path, _, _ = planner.run(batch)
    assert path.shape[-1] == 3 and torch.isfinite(path).all()
    assert draw_prediction(planner, ds, 0).ndim == 3
    with pytest.raises(ConfigError, match="bev_cell_m"):
        train(train_dataset, run, replace(cfg, resume=True, bev_cell_m=0.2), log=None)
    with pytest.raises(ConfigError, match="goal channel"):
        replace(cfg, goal_channel=True).validate()


@pytest.mark.slow
def test_cli_train_predict_and_refusals(train_dataset, tmp_path):
    run = tmp_path / "run"
    r = run_cli(
        "train",
        train_dataset,
        "-o",
        run,
        *tiny_train_args(batch_size=8, max_steps=3),
    )
    assert r.exit_code == 0, r.output
    assert "epoch 1" in r.output
    r = run_cli("predict", run, train_dataset, "--sample", "1", "-o", tmp_path / "p.png")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "p.png").is_file()
    r = run_cli("predict", run, train_dataset, "--sample", "99999", "-o", tmp_path / "q.png")
    assert_clean_error(r, "--sample 99999")
    # A damaged dataset is refused before any training.
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(train_dataset, bad)
    shard = next((bad / "envs").glob("*/shard-00000.h5"))
    shard.write_bytes(shard.read_bytes()[:500])
    r = run_cli("train", bad, "-o", tmp_path / "run2", "--max-steps", "1")
    assert_clean_error(r, "fails validation", "shard-00000.h5")
    assert not (tmp_path / "run2").exists()
    (run / "last.pt").write_bytes(b"not a checkpoint")
    r = run_cli("predict", run, train_dataset, "--checkpoint", "last", "-o", tmp_path / "z.png")
    assert_clean_error(r, "last.pt", "not a PyTorch checkpoint")


def test_core_never_imports_torch():
    code = (
        "import sys, ipmap, ipmap.dataset, ipmap.sources, ipmap.pipeline, cli.main; "
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
