"""``ipmap evaluate``: closed-loop evaluation of a trained planner in a world given as geometry.

Each episode starts the robot on the floor facing its goal. At every step the depth image is
ray-cast at the camera pose (the run's camera), the planner predicts a path, and the base
moves along its first ``replan_distance_m``; the motion is checked against the world's exact
obstacle footprints with the robot's radius. An episode succeeds within ``goal_tolerance_m``
of the goal and fails on a collision, on leaving the floor, or after ``max_steps``. The same
episodes are driven by two baselines: the straight line to the goal, and an oracle that sees
the true map and follows the shortest free path (Dijkstra on the world's grid, see
:mod:`ipmap.sim.world`). The totals are the success rate and SPL (success weighted by the ratio
of the shortest path's length to the driven one, Anderson et al. 2018), as iPlanner reports.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np
import torch
from numpy.typing import ArrayLike

from ipmap import __version__
from ipmap.config import EvalConfig
from ipmap.dataset import DatasetReader
from ipmap.errors import ConfigError, InputError
from ipmap.formats.iplanner_text import AtomicFolder, write_text_atomic
from ipmap.geometry.camera import Camera
from ipmap.inspect.render import (
    FONT,
    LEFT_PX,
    TITLE_PX,
    View,
    cell_scale,
    render_layer,
    titled,
    write_png,
)
from ipmap.maps.costmap import CostMap, Grid2D
from ipmap.sim.world import (
    Episode,
    FreeSpace,
    World,
    WorldConfig,
    load_world,
    path_length,
    sample_episodes,
)
from ipmap.train.bev import bev_image
from ipmap.train.config import TrainConfig
from ipmap.train.loop import Planner, checkpoint_path, load_checkpoint, pick_device
from ipmap.train.preview import MAP_PX, _bev_panel, _depth_panel, _fit

PLANNERS = ("planner", "straight", "oracle")
RESULTS = ("success", "collision", "left_floor", "timeout")
KIND = "ipmap-evaluate"
#: BGR drawing colours per planner, and the shortest path's.
COLOURS = {"planner": (230, 100, 0), "straight": (0, 140, 255), "oracle": (0, 170, 0)}
SHORTEST_COLOUR = (150, 150, 150)
DRAW_ORDER = ("oracle", "straight", "planner")


# the run ---------------------------------------------------------------------------------
@dataclass
class RunCamera:
    """What the robot of a run carries: its camera, where the camera sits on the base and
    the base's height above the floor, read from the run's training dataset."""

    camera: Camera
    """The stored images' camera."""
    T_base_cam: np.ndarray
    base_height_m: float
    dataset: str
    map_settings: dict = field(default_factory=dict)
    source_camera: Camera | None = None
    """The recording's camera, when the dataset's images were resized from it: depth is
    rendered at it and resized as the export did, so the network sees the same pixels."""

    def describe(self) -> dict:
        def cam(c: Camera) -> dict:
            return {
                "width": c.width,
                "height": c.height,
                "fx": c.fx,
                "fy": c.fy,
                "cx": c.cx,
                "cy": c.cy,
            }

        return {
            **cam(self.camera),
            "rendered_at": cam(self.source_camera or self.camera),
            "T_base_cam": np.round(self.T_base_cam, 6).tolist(),
            "base_height_m": round(self.base_height_m, 4),
            "dataset": self.dataset,
        }


def _source_camera(env_file: Path) -> Camera | None:
    """The recording's camera from an environment file's metadata, if it names one."""
    import h5py

    try:
        with h5py.File(env_file, "r") as f:
            c = json.loads(f.attrs["metadata"])["source"]["camera"]
        return Camera(
            int(c["width"]),
            int(c["height"]),
            float(c["fx"]),
            float(c["fy"]),
            float(c["cx"]),
            float(c["cy"]),
            float(c.get("depth_scale_m", 0.001)),
        )
    except (OSError, KeyError, TypeError, ValueError):
        return None


def run_camera(dataset: Path) -> RunCamera:
    """The camera, its pose on the base and the base height of the first environment of
    ``dataset`` (median over its frames)."""

    reader = DatasetReader(dataset, split=None)
    if not reader.envs:
        raise InputError(f"{dataset}: the dataset has no environment")
    env = reader.envs[0]
    T_bc = np.linalg.inv(env.T_world_base[0]) @ env.T_world_cam[0]
    cm = reader.cost_map(0)
    xy = env.T_world_base[:, :2, 3]
    ground = (
        cm.sample("ground_height", xy, outside=np.nan)
        if "ground_height" in cm.layers
        else np.full(len(xy), np.nan)
    )
    above = env.T_world_base[:, 2, 3] - ground
    if not np.isfinite(above).any():
        raise InputError(
            f"{dataset}: the map has no ground height under the base; give the base height"
        )
    settings = {
        k: cm.setting(s, k)
        for s, k in (
            ("cost", "robot_radius_m"),
            ("terrain", "obstacle_height_m"),
            ("terrain", "robot_height_m"),
        )
    }
    reader.close()
    src = _source_camera(env.env_file)
    if src is not None:
        r, c = src.with_size(env.camera.width, env.camera.height), env.camera
        if not np.allclose([r.fx, r.fy, r.cx, r.cy], [c.fx, c.fy, c.cx, c.cy], atol=1e-6):
            src = None  # not the camera these images were resized from
    return RunCamera(
        env.camera,
        T_bc,
        float(np.nanmedian(above)),
        str(dataset),
        {k: v for k, v in settings.items() if v is not None},
        src,
    )


def load_run(
    run_dir: Path, checkpoint: str = "best", device: str = "cpu", dataset: Path | None = None
):
    """(planner, train config, run camera) of a training run, without its cost maps."""

    run_dir = Path(run_dir)
    try:
        run_config = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{run_dir}: not a training run ({exc})") from None
    known = {f.name for f in fields(TrainConfig)}
    raw = {k: v for k, v in run_config.get("train_config", {}).items() if k in known}
    raw["image_size"] = tuple(raw.get("image_size", TrainConfig.image_size))
    cfg = TrainConfig(**raw)
    dev = pick_device(device)
    path = checkpoint_path(run_dir, checkpoint)
    state = load_checkpoint(path, dev)
    ds = Path(dataset) if dataset is not None else Path(run_config.get("dataset", ""))
    if not (ds / "manifest.json").is_file():
        raise InputError(
            f"{run_dir}: the run's dataset {ds} (its camera) is not there; give --dataset"
        )
    planner = Planner(cfg, dev, [])
    try:
        planner.net.load_state_dict(state["model"])
    except (KeyError, RuntimeError) as exc:
        raise InputError(
            f"{path}: the checkpoint does not fit the run's network ({str(exc).splitlines()[0]})"
        ) from None
    planner.net.eval()
    return planner, cfg, run_camera(ds)


# motion ----------------------------------------------------------------------------------
def base_pose(world: World, xy: np.ndarray, yaw: float, base_height_m: float) -> np.ndarray:
    """World-from-base pose at ``xy`` heading ``yaw``, on the floor (pitched with its slope,
    as the synthetic recordings are)."""
    c, s = math.cos(yaw), math.sin(yaw)
    eps = 0.05
    ahead = world.ground_z(
        np.array([[xy[0] + eps * c, xy[1] + eps * s], [xy[0] - eps * c, xy[1] - eps * s]])
    )
    pitch = -math.atan2(float(ahead[0] - ahead[1]), 2 * eps)
    cp, sp = math.cos(pitch), math.sin(pitch)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array(
        [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]]
    )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (xy[0], xy[1], float(world.ground_z(np.asarray(xy)[None])[0]) + base_height_m)
    return T


def advance(path: np.ndarray, distance_m: float, step_m: float = 0.02) -> np.ndarray:
    """Points (K, 2) every ``step_m`` along ``path`` (N, 2) from its start, up to
    ``distance_m`` of arc length (or its end), the last one exactly there."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    path = path[keep]
    s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    end = min(distance_m, float(s[-1]))
    t = np.append(np.arange(0.0, end, step_m), end)
    return np.column_stack([np.interp(t, s, path[:, 0]), np.interp(t, s, path[:, 1])])


@dataclass
class Outcome:
    result: str
    path_length_m: float
    steps: int
    driven: np.ndarray
    """(K, 2) the base's positions."""
    record: list = field(default_factory=list)
    """Per step, what the planner saw and predicted (figure episodes only)."""


def run_episode(
    world: World, ep: Episode, policy, cfg: EvalConfig, radius_m: float, record: bool = False
) -> Outcome:
    xy, yaw = ep.start.astype(np.float64), ep.start_yaw
    driven, length = [xy], 0.0
    rng = np.random.default_rng([cfg.seed, ep.index])
    records = []
    for step in range(1, cfg.max_steps + 1):
        path, extra = policy.plan(xy, yaw, ep, rng)
        if record and extra is not None:
            records.append(extra)
        pts = advance(
            np.vstack([xy[None], path[1:]]) if len(path) > 1 else xy[None], cfg.replan_distance_m
        )
        hit = np.flatnonzero(world.obstacle_distance(pts) < radius_m)
        off = np.flatnonzero(~world.on_ground(pts))
        home = np.flatnonzero(np.linalg.norm(pts - ep.goal, axis=1) <= cfg.goal_tolerance_m)
        # (point index, rank): the goal wins a tie, as it is reached at that very point.
        events = [
            (int(v[0]), rank, name)
            for rank, (v, name) in enumerate(
                ((home, "success"), (hit, "collision"), (off, "left_floor"))
            )
            if len(v)
        ]
        if events:
            k, _, name = min(events)
            pts = pts[: k + 1]
        length += path_length(pts)
        driven.append(pts[1:])
        if events:
            return Outcome(name, length, step, np.vstack(driven), records)
        if len(pts) > 1 and np.linalg.norm(pts[-1] - pts[-2]) > 1e-6:
            d = pts[-1] - pts[-2]
            yaw = math.atan2(d[1], d[0])
        xy = pts[-1]
    return Outcome("timeout", length, cfg.max_steps, np.vstack(driven), records)


# planners --------------------------------------------------------------------------------
class StraightLine:
    name = "straight"

    def plan(self, xy, yaw, ep, rng):
        return np.vstack([xy, ep.goal]), None


class Oracle:
    """Sees the true map: the shortest free path from where it is (one Dijkstra tree per
    episode, from the goal)."""

    name = "oracle"

    def plan(self, xy, yaw, ep, rng):
        path = ep.tree.path(xy, ep.goal)
        return (xy[None] if path is None else path), None


class TrainedPlanner:
    """The run's network on depth images ray-cast at the camera pose."""

    name = "planner"

    def __init__(self, planner, cfg, rc: RunCamera, world: World, ecfg: EvalConfig):
        self.planner, self.cfg, self.rc, self.world, self.ecfg = planner, cfg, rc, world, ecfg
        self.base_height_m = (
            ecfg.base_height_m if ecfg.base_height_m is not None else rc.base_height_m
        )
        h, w = cfg.image_size
        self.input_camera = rc.camera.with_size(w, h)
        self.grid = cfg.bev_grid()
        self.rays: np.ndarray | None = None
        self._dirs: np.ndarray | None = None
        self.seconds = self.cpu_seconds = 0.0
        self.calls = 0

    def _stored_rays(self) -> np.ndarray:
        """(H, W, 3) camera-frame rays (unit z) of the stored image's pixels: with a
        recording camera, the very pixels of it that the export's nearest resize kept."""
        if self._dirs is None:
            stored, src = self.rc.camera, self.rc.source_camera
            rx, ry = (src or stored).ray_grid()
            if src is not None and (src.width, src.height) != (stored.width, stored.height):
                index = np.arange(src.width * src.height, dtype=np.float64).reshape(
                    src.height, src.width
                )
                pick = cv2.resize(
                    index, (stored.width, stored.height), interpolation=cv2.INTER_NEAREST
                ).astype(np.int64)
                rx, ry = rx.ravel()[pick], ry.ravel()[pick]
            self._dirs = np.dstack([rx, ry, np.ones_like(rx)]).astype(np.float32)
        return self._dirs

    def depth(self, T_world_cam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The network's input image made as the training data was: whole millimetres at
        the stored image's pixels, 0 beyond the trainer's depth range, nearest-resized to
        the network input."""
        import open3d.core as o3c

        dirs = self._stored_rays()
        d_w = dirs.reshape(-1, 3) @ T_world_cam[:3, :3].T.astype(np.float32)
        rays = np.concatenate(
            [np.broadcast_to(T_world_cam[:3, 3].astype(np.float32), d_w.shape), d_w], axis=1
        )
        # Unit z in the camera: the hit distance is the depth itself.
        d = self.world.scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy().reshape(dirs.shape[:2])
        d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
        if self.ecfg.depth_noise > 0:
            d *= (1.0 + self.ecfg.depth_noise * rng.standard_normal(d.shape)).astype(np.float32)
        if self.ecfg.dropout > 0:
            d[rng.random(d.shape) < self.ecfg.dropout] = 0.0
        d = np.round(d * 1000.0) * np.float32(0.001)
        d[(d <= 0) | (d > self.cfg.max_depth_m)] = 0.0
        h, w = self.cfg.image_size
        if d.shape != (h, w):
            d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
        return d.astype(np.float32)

    def _goal_angle(self, goal: np.ndarray) -> np.ndarray:
        if self.rays is None:
            rx, ry = self.input_camera.ray_grid()
            rays = np.dstack([rx, ry, np.ones_like(rx)]) @ self.rc.T_base_cam[:3, :3].T
            self.rays = np.arctan2(rays[..., 1], rays[..., 0])
        a = self.rays - math.atan2(goal[1], goal[0])
        return np.angle(np.exp(1j * a)).astype(np.float32)

    @torch.no_grad()
    def plan(self, xy, yaw, ep, rng):
        t0, c0 = time.perf_counter(), time.process_time()
        T_wb = base_pose(self.world, xy, yaw, self.base_height_m)
        T_wc = T_wb @ self.rc.T_base_cam
        depth = self.depth(T_wc, rng)
        goal_w = np.array(
            [
                ep.goal[0],
                ep.goal[1],
                float(self.world.ground_z(ep.goal[None])[0]) + self.base_height_m,
            ]
        )
        T_bw = np.linalg.inv(T_wb)
        goal = T_bw[:3, :3] @ goal_w + T_bw[:3, 3]
        far = float(np.linalg.norm(goal[:2]))
        if self.ecfg.goal_horizon_m > 0 and far > self.ecfg.goal_horizon_m:
            goal = goal * (self.ecfg.goal_horizon_m / far)
        dev = self.planner.device
        depth_t = torch.from_numpy(depth)[None, None].to(dev)
        goal_t = torch.from_numpy(goal.astype(np.float32))[None].to(dev)
        angle = bev = None
        if self.cfg.goal_channel:
            angle = torch.from_numpy(self._goal_angle(goal))[None, None].to(dev)
        bev_np = None
        if self.grid is not None:
            bev_np = bev_image(self.grid, depth, self.input_camera, self.rc.T_base_cam, goal)
            bev = torch.from_numpy(bev_np)[None].to(dev)
        kp, fear = self.planner.net(depth_t, goal_t, angle, bev)
        path_b = self.planner.spline(kp)[0].cpu().numpy().astype(np.float64)
        path_w = path_b @ T_wb[:3, :3].T + T_wb[:3, 3]
        self.seconds += time.perf_counter() - t0
        self.cpu_seconds += time.process_time() - c0
        self.calls += 1
        extra = {
            "depth": depth,
            "bev": bev_np,
            "path_base": path_b,
            "path_world": path_w,
            "T_world_cam": T_wc,
            "fear": float(fear[0]),
        }
        return path_w[:, :2], extra


# totals ----------------------------------------------------------------------------------
def spl(success: ArrayLike, shortest_m: ArrayLike, driven_m: ArrayLike) -> float:
    """Success weighted by path length: mean of S_i * l_i / max(p_i, l_i)."""
    s = np.asarray(success, np.float64)
    if len(s) == 0:
        return float("nan")
    short, p = np.asarray(shortest_m, np.float64), np.asarray(driven_m, np.float64)
    return float(np.mean(s * short / np.maximum(np.maximum(p, short), 1e-12)))


def totals(rows: list[dict]) -> dict:
    n = len(rows)
    res = np.array([r["result"] for r in rows])
    out: dict[str, float] = {"episodes": n}
    if n == 0:
        return out
    for name in RESULTS:
        out[f"{name}_rate" if name != "success" else "success_rate"] = round(
            float((res == name).mean()), 4
        )
    out["spl"] = round(
        spl(
            res == "success",
            [r["shortest_length_m"] for r in rows],
            [r["path_length_m"] for r in rows],
        ),
        4,
    )
    out["mean_steps"] = round(float(np.mean([r["steps"] for r in rows])), 2)
    return out


# pictures --------------------------------------------------------------------------------
def _map_view(cm, max_px: int, min_px: int):
    """The occupancy picture of ``cm`` (render_layer) and world xy -> its pixels: the same
    cell scale as render_layer, offset by its margins (title line above, ticks at the left)."""

    ex, ey = cm.grid.extent_m
    title = (
        f"the world's free space at the robot's height | {cm.resolution_m:g} m cells | "
        f"{ex:.1f} x {ey:.1f} m"
    )
    img = render_layer(cm, "occupancy", max_px=max_px, min_px=min_px, title=title)
    view = View(cm, cell_scale(cm.grid.shape, max_px, min_px))
    offset = np.array([LEFT_PX, TITLE_PX], np.float64)

    def px(xy: np.ndarray) -> np.ndarray:
        return np.round(view.px(np.asarray(xy)[..., :2]) + offset).astype(np.int32)

    return img, px


def _draw_paths(img, px, ep: Episode, driven: dict, thick: int = 2) -> None:
    cv2.polylines(img, [px(ep.shortest).reshape(-1, 1, 2)], False, SHORTEST_COLOUR, 1, cv2.LINE_AA)
    # Widest first, so that paths driven alike stay visible one over the other.
    for k, name in enumerate(sorted(driven, key=DRAW_ORDER.index)):
        out = driven[name]
        p = px(out.driven).reshape(-1, 1, 2)
        cv2.polylines(img, [p], False, COLOURS[name], thick + 2 - k, cv2.LINE_AA)
        if out.result in ("collision", "left_floor"):
            cv2.drawMarker(
                img, tuple(int(v) for v in p[-1, 0]), COLOURS[name], cv2.MARKER_TILTED_CROSS, 12, 2
            )
    cv2.circle(img, tuple(int(v) for v in px(ep.start)), 5, (0, 200, 0), -1)
    cv2.drawMarker(img, tuple(int(v) for v in px(ep.goal)), (0, 0, 230), cv2.MARKER_CROSS, 14, 2)


def _key(img: np.ndarray) -> np.ndarray:
    """Bars naming the planners' colours and the markers of :func:`_draw_paths`, wrapped to
    the image's width."""

    def line(col):
        return lambda b, x: cv2.line(b, (x, 14), (x + 24, 14), col, 3)

    items = [
        (name, line(col), 30) for name, col in (*COLOURS.items(), ("shortest", SHORTEST_COLOUR))
    ]
    items += [
        ("start", lambda b, x: cv2.circle(b, (x + 7, 14), 5, (0, 200, 0), -1), 18),
        (
            "goal",
            lambda b, x: cv2.drawMarker(b, (x + 7, 14), (0, 0, 230), cv2.MARKER_CROSS, 14, 2),
            18,
        ),
        (
            "collision / left floor",
            lambda b, x: cv2.drawMarker(
                b, (x + 7, 14), (60, 60, 60), cv2.MARKER_TILTED_CROSS, 12, 2
            ),
            18,
        ),
    ]
    rows, bar, x = [], np.full((28, img.shape[1], 3), 255, np.uint8), 8
    for name, draw, text_dx in items:
        w = text_dx + cv2.getTextSize(name, FONT, 0.5, 1)[0][0] + 16
        if x + w > img.shape[1] and x > 8:
            rows.append(bar)
            bar, x = np.full((28, img.shape[1], 3), 255, np.uint8), 8
        draw(bar, x)
        cv2.putText(bar, name, (x + text_dx, 19), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x += w
    return np.vstack([img, *rows, bar])


def overview(world: World, cm, episodes: list[Episode], outcomes: dict) -> np.ndarray:
    """The top-down world with every episode's driven paths."""

    img, px = _map_view(cm, 1400, 700)
    for ep in episodes:
        _draw_paths(img, px, ep, {n: outcomes[n][ep.index] for n in outcomes})
    rates = ", ".join(
        f"{n} {np.mean([o.result == 'success' for o in outcomes[n]]):.0%}" for n in outcomes
    )
    return titled(
        _key(img), f"{Path(world.source).name}: {len(episodes)} episodes, success {rates}"
    )


def _crop(cm, lo: np.ndarray, hi: np.ndarray):
    """The cells of ``cm`` between world corners ``lo`` and ``hi``, clipped to the map."""

    g = cm.grid
    i0 = np.clip(np.floor(g.world_to_cell(lo)).astype(int), 0, np.array(g.shape) - 1)
    i1 = np.clip(np.ceil(g.world_to_cell(hi)).astype(int) + 1, i0 + 1, np.array(g.shape))
    layers = {k: v[i0[0] : i1[0], i0[1] : i1[1]] for k, v in cm.layers.items()}
    grid = Grid2D(
        g.origin_xy + i0 * g.resolution_m, g.resolution_m, (int(i1[0] - i0[0]), int(i1[1] - i0[1]))
    )
    return CostMap(grid, layers, frame=cm.frame)


def episode_figure(cm, ep: Episode, outs: dict, tp: TrainedPlanner) -> np.ndarray:
    """One episode: its map with the driven paths, then the depth image (predicted path
    projected) and the bird's-eye input of the planner at its first, middle and last steps."""
    from ipmap.inspect.render import TITLE_PX, titled

    panel_h = MAP_PX + TITLE_PX

    pts = np.vstack([ep.shortest, *(o.driven for o in outs.values())])
    sub = _crop(cm, pts.min(0) - 2.0, pts.max(0) + 2.0)
    m, px = _map_view(sub, 480, 480)
    _draw_paths(m, px, ep, outs)
    text = "; ".join(
        f"{n} {o.result} {o.path_length_m:.1f} m in {o.steps} steps" for n, o in outs.items()
    )
    rows = [titled(_key(m), f"episode {ep.index}: shortest {ep.shortest_length_m:.1f} m; {text}")]
    rec = outs["planner"].record
    if rec:
        picks = sorted({0, len(rec) // 2, len(rec) - 1})
        tiles = []
        for k in picks:
            r = rec[k]
            d = _fit(
                _depth_panel(
                    r["depth"],
                    r["path_world"],
                    r["T_world_cam"],
                    tp.input_camera,
                    tp.cfg.max_depth_m,
                    panel_h,
                ),
                200,
            )
            if r["bev"] is not None:
                bev = _bev_panel(r["bev"], tp.grid, r["path_base"], panel_h)
                d = np.hstack([d, _fit(bev, 200)])
            tiles.append(titled(d, f"step {k + 1}: fear {r['fear']:.2f}"))
        strip = np.hstack(tiles)
        rows.append(strip)
    w = max(r.shape[1] for r in rows)
    rows = [
        cv2.copyMakeBorder(r, 0, 0, 0, w - r.shape[1], cv2.BORDER_CONSTANT, value=(255, 255, 255))
        for r in rows
    ]
    return np.vstack(rows)


# output ----------------------------------------------------------------------------------
def check_output(out: Path) -> None:
    """Refuse to replace anything but an earlier evaluation (never through a symlink)."""
    if out.is_symlink():
        raise ConfigError(f"{out}: is a symbolic link; give a plain folder")
    if not out.exists():
        return
    try:
        mine = json.loads((out / "eval.json").read_text()).get("kind") == KIND
    except (OSError, ValueError, AttributeError):
        mine = False
    if not mine:
        raise ConfigError(f"{out}: exists and is not an ipmap evaluation; give another -o")


def evaluate_run(
    run_dir: Path | str,
    world_path: Path | str,
    out_dir: Path | str,
    cfg: EvalConfig | None = None,
    dataset: Path | str | None = None,
    device: str = "cpu",
    progress_factory=None,
    log=None,
) -> dict:
    """Evaluate RUN_DIR's planner and both baselines in WORLD; write OUT_DIR (eval.json,
    episodes.png, episode_*.png) and return a summary (with timing.json's figures)."""

    cfg = cfg or EvalConfig()
    cfg.validate()
    run_dir, out = Path(run_dir), Path(out_dir)
    check_output(out)
    planner, tcfg, rc = load_run(
        run_dir, cfg.checkpoint, device, None if dataset is None else Path(dataset)
    )
    ms = rc.map_settings

    def pick(mine, key, default):
        return mine if mine is not None else float(ms.get(key, default))

    radius = pick(cfg.robot_radius_m, "robot_radius_m", 0.3)
    wcfg = WorldConfig(
        resolution_m=cfg.resolution_m,
        floor_z_m=cfg.floor_z_m,
        obstacle_height_m=pick(cfg.obstacle_height_m, "obstacle_height_m", 0.2),
        robot_height_m=pick(cfg.robot_height_m, "robot_height_m", 0.7),
    )
    t0 = time.perf_counter()
    world = load_world(world_path, wcfg)
    space = FreeSpace(world, radius, cfg.plan_margin_m)
    episodes = sample_episodes(space, cfg.episodes, cfg.seed, cfg.distance_m, cfg.require_obstacle)
    setup_s = time.perf_counter() - t0
    tp = TrainedPlanner(planner, tcfg, rc, world, cfg)
    policies = {"planner": tp, "straight": StraightLine(), "oracle": Oracle()}
    outcomes: dict[str, list[Outcome]] = {n: [] for n in policies}
    bar = (
        progress_factory(len(episodes) * len(policies), "evaluate", "episode")
        if progress_factory
        else None
    )
    for ep in episodes:
        for name, policy in policies.items():
            outcomes[name].append(
                run_episode(
                    world,
                    ep,
                    policy,
                    cfg,
                    radius,
                    record=name == "planner" and ep.index < cfg.figures,
                )
            )
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    rows = []
    for ep in episodes:
        row = {
            "index": ep.index,
            "start": np.round(ep.start, 4).tolist(),
            "start_yaw": round(ep.start_yaw, 6),
            "goal": np.round(ep.goal, 4).tolist(),
            "shortest_length_m": round(ep.shortest_length_m, 4),
            "straight_line_blocked": ep.straight_line_blocked,
            "planners": {},
        }
        for name in policies:
            o = outcomes[name][ep.index]
            row["planners"][name] = {
                "result": o.result,
                "path_length_m": round(o.path_length_m, 4),
                "steps": o.steps,
                "spl": round(
                    spl([o.result == "success"], [ep.shortest_length_m], [o.path_length_m]), 4
                ),
            }
        rows.append(row)

    def flat(name: str, sel) -> list[dict]:
        return [
            {**r["planners"][name], "shortest_length_m": r["shortest_length_m"]}
            for r in rows
            if sel(r)
        ]

    summary = {name: totals(flat(name, lambda r: True)) for name in policies}
    blocked = {name: totals(flat(name, lambda r: r["straight_line_blocked"])) for name in policies}
    doc = {
        "kind": KIND,
        "ipmap_version": __version__,
        "run": str(run_dir),
        "checkpoint": cfg.checkpoint,
        "world": world.describe(),
        "config": asdict(cfg)
        | {
            "robot_radius_m": radius,
            "obstacle_height_m": wcfg.obstacle_height_m,
            "robot_height_m": wcfg.robot_height_m,
        },
        "camera": rc.describe() | {"base_height_m": tp.base_height_m},
        "shortest_paths": "Dijkstra on the world grid (16-connected), shortened by line of "
        "sight, clearance >= robot radius + plan margin",
        "totals": summary,
        "totals_straight_line_blocked": blocked,
        "episodes": rows,
    }
    timing = {
        "setup_s": round(setup_s, 3),
        "planner_steps": tp.calls,
        "planner_step_s": round(tp.seconds / max(tp.calls, 1), 5),
        "planner_step_cpu_s": round(tp.cpu_seconds / max(tp.calls, 1), 5),
        "planner_steps_per_s": round(tp.calls / max(tp.seconds, 1e-9), 2),
        "torch_threads": torch.get_num_threads(),
    }
    with AtomicFolder(out) as tmp:
        cm = world.cost_map(radius)
        write_png(tmp / "episodes.png", overview(world, cm, episodes, outcomes))
        for ep in episodes[: cfg.figures]:
            write_png(
                tmp / f"episode_{ep.index:03d}.png",
                episode_figure(cm, ep, {n: outcomes[n][ep.index] for n in policies}, tp),
            )
        write_text_atomic(tmp / "timing.json", json.dumps(timing, indent=1))
        write_text_atomic(tmp / "eval.json", json.dumps(doc, indent=1))
    if log is not None:
        for name, s in summary.items():
            log(
                f"{name}: success {s['success_rate']:.0%}, SPL {s['spl']:.3f}, collisions "
                f"{s['collision_rate']:.0%}, timeouts {s['timeout_rate']:.0%}"
            )
        log(f"planner: {timing['planner_steps_per_s']:.1f} planning steps per second")
    return {
        "output": str(out),
        "episodes": len(episodes),
        "totals": summary,
        "totals_straight_line_blocked": blocked,
        "rows": rows,
        "timing": timing,
    }


__all__ = [
    "EvalConfig",
    "Oracle",
    "StraightLine",
    "TrainedPlanner",
    "advance",
    "evaluate_run",
    "load_run",
    "run_camera",
    "run_episode",
    "spl",
    "totals",
]
