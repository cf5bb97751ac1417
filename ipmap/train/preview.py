"""Pictures of predictions: the path on the cost map, projected into the depth image, and
on the bird's-eye input when the network reads one."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ipmap.inspect.render import (
    LEGEND_PX,
    PATH_BGR,
    TITLE_PX,
    LayerStyle,
    LinearNorm,
    Scale,
    crop_window,
    layer_scale,
    legend,
    pad_to,
    render_layer,
    titled,
    titled_line,
    write_png,
)

MAP_PX = 340
"""Side of the map crop in every row, pixels: with one crop size per figure, every row has
the same metres per pixel."""
MARGIN_M = 2.0
DEPTH_STYLE = LayerStyle("depth", "m", cv2.COLORMAP_VIRIDIS, reverse=True, range="fixed")
NO_DEPTH_BGR = (40, 40, 40)


def _depth_panel(
    depth_m: np.ndarray,
    path_world: np.ndarray,
    T_world_cam: np.ndarray,
    camera,
    max_depth_m: float,
    height: int,
) -> np.ndarray:
    """The depth image (near yellow, far purple) with the path projected, under a title, with
    a colour bar in metres beside it."""
    valid = depth_m > 0
    sc = Scale(
        DEPTH_STYLE,
        LinearNorm(0.0, max_depth_m),
        swatches=[("no depth", NO_DEPTH_BGR)] if (~valid).any() else [],
    )
    if valid.any():
        sc.data_min, sc.data_max = float(depth_m[valid].min()), float(depth_m[valid].max())
    img = sc.bgr(depth_m)
    img[~valid] = NO_DEPTH_BGR
    T = np.linalg.inv(T_world_cam)
    p = path_world @ T[:3, :3].T + T[:3, 3]
    front = p[:, 2] > 0.1
    if front.sum() >= 2:
        u = camera.fx * p[front, 0] / p[front, 2] + camera.cx
        v = camera.fy * p[front, 1] / p[front, 2] + camera.cy
        pts = np.round(np.stack([u, v], 1)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, (255, 255, 255), 3, cv2.LINE_AA)
        cv2.polylines(img, [pts], False, PATH_BGR, 1, cv2.LINE_AA)
    img = _fit(img, MAP_PX)
    out = np.full((height, img.shape[1] + LEGEND_PX, 3), 255, np.uint8)
    out[TITLE_PX : TITLE_PX + img.shape[0], : img.shape[1]] = img
    out[TITLE_PX:, img.shape[1] :] = legend(height - TITLE_PX, sc, "depth", north=False)
    titled_line(out, "depth image, predicted path (blue, as on the map)")
    return out


def _bev_panel(
    bev: np.ndarray, grid, path_base: np.ndarray, height: int, scale: int = 6
) -> np.ndarray:
    """The bird's-eye input as the network sees it (points per cell, all height bands, in
    grey; the goal line in blue) with the predicted path (red); forward is up, left is left."""
    h, w = grid.shape
    occ = np.log1p(np.expm1(bev[:-1]).sum(0))
    grey = (255 * occ / max(float(occ.max()), 1e-6)).astype(np.uint8)
    img = np.dstack([np.maximum(grey, (200 * bev[-1]).astype(np.uint8)), grey, grey])
    img = cv2.resize(img[::-1, ::-1], (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    # Rows run forward in x, columns in y from the right: flip both for display.
    u = (w - (path_base[:, 1] + grid.lateral_m / 2) / grid.cell_m) * scale
    v = (h - path_base[:, 0] / grid.cell_m) * scale
    pts = np.round(np.stack([u, v], 1)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [pts], False, (0, 0, 255), 2, cv2.LINE_AA)
    img = _fit(img, MAP_PX)
    out = np.full((height, img.shape[1] + 10, 3), 255, np.uint8)
    out[TITLE_PX : TITLE_PX + img.shape[0], : img.shape[1]] = img
    titled_line(out, f"bird's-eye input, {grid.cell_m:g} m cells, forward up, path red")
    return out


def _fit(img: np.ndarray, h: int) -> np.ndarray:
    return cv2.resize(
        img, (max(1, round(img.shape[1] * h / img.shape[0])), h), interpolation=cv2.INTER_AREA
    )


@torch.no_grad()
def _predict(planner, ds, index: int) -> dict:
    """Runs the planner on one sample; the path and goal in the world, and what the row
    shows."""
    item = ds[index]
    batch = {k: v[None] for k, v in item.items()}
    path, fear, c = planner.run(batch)
    return _sample(
        ds,
        index,
        item,
        path[0].cpu().numpy(),
        float(fear[0]),
        float(c.point_cost.max()),
        bool(c.collides[0]),
    )


def _sample(
    ds, index: int, item: dict, path_base: np.ndarray, fear: float, max_cost: float, collides: bool
) -> dict:
    """What a row shows of sample ``index`` and a path (N, 3) in its planning frame."""
    T_wb = item["T_world_base"].numpy().astype(np.float64)
    p = np.asarray(path_base, np.float64)
    env_id, _, frame = ds.reader.locate(index)
    return {
        "item": item,
        "path_base": p,
        "world": p @ T_wb[:3, :3].T + T_wb[:3, 3],
        "goal": T_wb[:3, :3] @ item["goal"].numpy() + T_wb[:3, 3],
        "env_id": env_id,
        "frame": frame,
        "fear": fear,
        "max_cost": max_cost,
        "collides": collides,
    }


def _extent(smp: dict) -> tuple[np.ndarray, float]:
    """Centre of a sample's path and goal, and the half side of the square that holds them."""
    pts = np.vstack([smp["world"][:, :2], smp["goal"][None, :2]])
    lo, hi = pts.min(0), pts.max(0)
    return (lo + hi) / 2, float((hi - lo).max()) / 2


def _cost_limits(ds, env_ids) -> tuple[float, float]:
    """One cost colour range for a figure: the widest of the environments' own."""
    return 0.0, max(layer_scale(ds.reader.cost_map(k), "cost").hi for k in set(env_ids))


def _row(planner, ds, smp: dict, half_m: float, limits: tuple[float, float]) -> np.ndarray:
    """[cost map crop with the predicted path and the start->goal pair | depth image with the
    path projected | with bev input, the bird's-eye grid with the path]."""
    env = ds.reader.envs[smp["env_id"]]
    cm = ds.reader.cost_map(smp["env_id"])
    centre, _ = _extent(smp)
    sub = crop_window(cm, centre, half_m)
    world, goal_w = smp["world"], smp["goal"]
    threshold = getattr(planner.cfg, "collision_cost", None)
    m = render_layer(
        sub,
        "cost",
        world,
        np.array([[world[0], goal_w]]),
        max_px=MAP_PX,
        min_px=MAP_PX,
        title=f"cost map, {2 * half_m:.0f} m square",
        limits=limits,
        threshold=threshold,
        path_ends=False,
    )
    item = smp["item"]
    h, w = ds.image_size or item["depth"].shape[1:]
    camera = ds.camera(smp["env_id"], (h, w))
    panels = [
        m,
        _depth_panel(
            item["depth"][0].numpy(),
            world,
            env.T_world_cam[smp["frame"]],
            camera,
            planner.cfg.max_depth_m,
            m.shape[0],
        ),
    ]
    if "bev" in item:
        panels.append(_bev_panel(item["bev"].numpy(), ds.bev, smp["path_base"], m.shape[0]))
    height = max(p.shape[0] for p in panels)
    thr = "" if threshold is None else f" (collision > {threshold:g})"
    text = (
        f"{env.name} frame {smp['frame']}: fear {smp['fear']:.2f}, max cost on the path "
        f"{smp['max_cost']:.2f}{thr}{' COLLIDES' if smp['collides'] else ''}"
    )
    return titled(np.hstack([pad_to(p, height, p.shape[1]) for p in panels]), text)


def _figure(planner, ds, samples: list[dict]) -> np.ndarray:
    """Rows with one map scale, one cost colour range and one width."""
    half = max(_extent(s)[1] for s in samples) + MARGIN_M
    limits = _cost_limits(ds, [s["env_id"] for s in samples])
    rows = [_row(planner, ds, s, half, limits) for s in samples]
    w = max(r.shape[1] for r in rows)
    return np.vstack([pad_to(r, r.shape[0], w) for r in rows])


def draw_prediction(planner, ds, index: int) -> np.ndarray:
    """One row: [cost map with the predicted path (blue) and start->goal pair | depth image
    with the path projected (and its colour bar) | with bev input, the bird's-eye grid with
    the path]."""
    return _figure(planner, ds, [_predict(planner, ds, index)])


def write_previews(planner, ds, out: Path, n: int) -> None:
    """Rows for ``n`` evenly spaced samples of ``ds`` stacked into one PNG, all at one map
    scale and one cost colour range."""
    picks = np.unique(np.linspace(0, len(ds) - 1, min(n, len(ds))).round().astype(int))
    was_training = planner.net.training
    planner.net.eval()
    try:
        samples = [_predict(planner, ds, int(i)) for i in picks]
    finally:
        planner.net.train(was_training)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_png(out, _figure(planner, ds, samples))


__all__ = ["draw_prediction", "write_previews"]
