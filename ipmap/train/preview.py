"""Pictures of predictions: the path on the cost map, projected into the depth image, and
on the bird's-eye input when the network reads one."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ipmap.render import render_layer, titled, write_png

ROW_HEIGHT = 360


def _depth_panel(depth_m: np.ndarray, path_world: np.ndarray, T_world_cam: np.ndarray,
                 camera, max_depth_m: float) -> np.ndarray:
    z = np.clip(depth_m / max_depth_m, 0, 1)
    img = cv2.applyColorMap((255 * (1 - z)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img[depth_m <= 0] = (40, 40, 40)
    T = np.linalg.inv(T_world_cam)
    p = path_world @ T[:3, :3].T + T[:3, 3]
    front = p[:, 2] > 0.1
    if front.sum() >= 2:
        u = camera.fx * p[front, 0] / p[front, 2] + camera.cx
        v = camera.fy * p[front, 1] / p[front, 2] + camera.cy
        pts = np.round(np.stack([u, v], 1)).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, (255, 255, 255), 3, cv2.LINE_AA)
        cv2.polylines(img, [pts], False, (0, 0, 255), 1, cv2.LINE_AA)
    return img


def _bev_panel(bev: np.ndarray, grid, path_base: np.ndarray, scale: int = 6) -> np.ndarray:
    """The bird's-eye input as the network sees it (points per cell, all height bands, in
    grey; the goal line in blue) with the predicted path (red); forward is up, left is
    left."""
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
    return img


def _fit(img: np.ndarray, h: int) -> np.ndarray:
    return cv2.resize(img, (max(1, round(img.shape[1] * h / img.shape[0])), h),
                      interpolation=cv2.INTER_AREA)


@torch.no_grad()
def draw_prediction(planner, ds, index: int) -> np.ndarray:
    """One row: [cost map with the predicted path (blue) and start->goal arrow | depth image
    with the path projected | with bev input, the bird's-eye grid with the path]."""
    item = ds[index]
    batch = {k: v[None] for k, v in item.items()}
    path, fear, c = planner.run(batch)
    T_wb = item["T_world_base"].numpy().astype(np.float64)
    p = path[0].cpu().numpy().astype(np.float64)
    world = p @ T_wb[:3, :3].T + T_wb[:3, 3]
    goal_w = T_wb[:3, :3] @ item["goal"].numpy() + T_wb[:3, 3]
    # The sample's metadata from the reader's index; its image is already in ``item``.
    env_id, _, frame = ds.reader.locate(index)
    env = ds.reader.envs[env_id]
    cm = ds.reader.cost_map(env_id)
    # Crop the map to the neighbourhood of the sample so the path is visible.
    lo = np.minimum(world[:, :2].min(0), goal_w[:2]) - 3.0
    hi = np.maximum(world[:, :2].max(0), goal_w[:2]) + 3.0
    sub = _crop(cm, lo, hi)
    pairs = np.array([[world[0], goal_w]])
    m = render_layer(sub, "cost", world, pairs, max_px=ROW_HEIGHT, min_px=ROW_HEIGHT)
    h, w = ds.image_size or item["depth"].shape[1:]
    camera = ds.camera(env_id, (h, w))
    d = _depth_panel(item["depth"][0].numpy(), world, env.T_world_cam[frame], camera,
                     planner.cfg.max_depth_m)
    panels = [_fit(m, ROW_HEIGHT), _fit(d, ROW_HEIGHT)]
    if "bev" in item:
        panels.append(_fit(_bev_panel(item["bev"].numpy(), ds.bev, p), ROW_HEIGHT))
    text = (f"{env.name} frame {frame}: fear {float(fear[0]):.2f}, max cost "
            f"{float(c.point_cost.max()):.2f}{' COLLIDES' if bool(c.collides[0]) else ''}")
    return titled(np.hstack(panels), text)


def _crop(cm, lo: np.ndarray, hi: np.ndarray):
    from ipmap.costmap import CostMap, Grid2D

    g = cm.grid
    i0 = np.clip(np.floor(g.world_to_cell(lo)).astype(int), 0, np.array(g.shape) - 1)
    i1 = np.clip(np.ceil(g.world_to_cell(hi)).astype(int) + 1, i0 + 1, np.array(g.shape))
    layers = {k: v[i0[0]:i1[0], i0[1]:i1[1]] for k, v in cm.layers.items()}
    grid = Grid2D(g.origin_xy + i0 * g.resolution_m, g.resolution_m, tuple(int(v) for v in
                                                                         (i1 - i0)))
    return CostMap(grid, layers, frame=cm.frame)


def write_previews(planner, ds, out: Path, n: int) -> None:
    """Rows for ``n`` evenly spaced samples of ``ds`` stacked into one PNG."""
    picks = np.unique(np.linspace(0, len(ds) - 1, min(n, len(ds))).round().astype(int))
    was_training = planner.net.training
    planner.net.eval()
    try:
        rows = [draw_prediction(planner, ds, int(i)) for i in picks]
    finally:
        planner.net.train(was_training)
    w = max(r.shape[1] for r in rows)
    rows = [cv2.copyMakeBorder(r, 0, 0, 0, w - r.shape[1], cv2.BORDER_CONSTANT,
                               value=(255, 255, 255)) for r in rows]
    out.parent.mkdir(parents=True, exist_ok=True)
    write_png(out, np.vstack(rows))


__all__ = ["draw_prediction", "write_previews"]
