"""Top-down map images (north up, scale bar, colour legend), drawn with OpenCV, headless."""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

from ipmap.atomic import temp_path
from ipmap.costmap import OBSTACLE, UNKNOWN, CostMap
from ipmap.errors import ConfigError

LAYERS = ("cost", "esdf", "occupancy", "height", "slope", "step", "traversable")
_LAYER_KEY = {"height": "ground_height"}
FONT = cv2.FONT_HERSHEY_SIMPLEX


class View:
    """Maps world (x, y) to pixels of a rendered layer (north = +y up, east = +x right)."""

    def __init__(self, cm: CostMap, scale: int) -> None:
        self.cm, self.scale = cm, scale
        self.h = cm.grid.shape[1] * scale
        self.w = cm.grid.shape[0] * scale

    def px(self, xy: np.ndarray) -> np.ndarray:
        c = self.cm.grid.world_to_cell(np.asarray(xy, float))
        u = (c[..., 0] + 0.5) * self.scale
        v = self.h - (c[..., 1] + 0.5) * self.scale
        return np.stack([u, v], -1)


def _to_image(arr: np.ndarray) -> np.ndarray:
    """[ix, iy] array -> image rows (north up)."""
    return np.ascontiguousarray(arr.T[::-1])


def _colorize(cm: CostMap, layer: str) -> tuple[np.ndarray, tuple, str, int | None]:
    """BGR image of a layer plus (vmin, vmax), units and the OpenCV colormap used."""
    if layer == "occupancy":
        occ = _to_image(cm.layer("occupancy"))
        img = np.full((*occ.shape, 3), 255, np.uint8)
        img[occ == UNKNOWN] = (150, 150, 150)
        img[occ == OBSTACLE] = (20, 20, 20)
        return img, (None, None), "", None
    arr = _to_image(cm.layer(_LAYER_KEY.get(layer, layer))).astype(np.float64)
    finite = np.isfinite(arr)
    if layer == "esdf":
        vmin, vmax, cmap = -0.5, 3.0, cv2.COLORMAP_TURBO
    elif layer == "cost":
        vmin = 0.0
        vmax = float(np.percentile(arr[finite], 99.5)) if finite.any() else 1.0
        cmap = cv2.COLORMAP_INFERNO
    else:
        vals = arr[finite]
        vmin, vmax = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
        cmap = cv2.COLORMAP_VIRIDIS
    if vmax <= vmin:
        vmax = vmin + 1e-6
    norm = np.clip((np.where(finite, arr, vmax) - vmin) / (vmax - vmin), 0, 1)
    img = cv2.applyColorMap((norm * 255).astype(np.uint8), cmap)
    units = {"esdf": "m", "height": "m", "cost": "", "slope": "rad", "step": "m"}.get(layer, "")
    return img, (vmin, vmax), units, cmap


def _nice_length(target_m: float) -> float:
    exp = 10 ** math.floor(math.log10(max(target_m, 1e-6)))
    for m in (1, 2, 5, 10):
        if m * exp >= target_m:
            return m * exp
    return 10 * exp


def _draw_scale_bar(img: np.ndarray, res_px_m: float) -> None:
    h, w = img.shape[:2]
    length_m = _nice_length(w / 6 / res_px_m)
    L = int(round(length_m * res_px_m))
    x0, y0 = 15, h - 20
    cv2.rectangle(img, (x0 - 6, y0 - 24), (x0 + L + 60, y0 + 10), (255, 255, 255), -1)
    cv2.line(img, (x0, y0), (x0 + L, y0), (0, 0, 0), 3)
    for x in (x0, x0 + L):
        cv2.line(img, (x, y0 - 6), (x, y0 + 6), (0, 0, 0), 2)
    label = f"{length_m:g} m"
    cv2.putText(img, label, (x0 + L + 6, y0 + 5), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)


def _north_arrow(img: np.ndarray) -> None:
    w = img.shape[1]
    cv2.arrowedLine(img, (w - 25, 55), (w - 25, 25), (255, 255, 255), 3, tipLength=0.4)
    cv2.arrowedLine(img, (w - 25, 55), (w - 25, 25), (0, 0, 0), 1, tipLength=0.4)
    cv2.putText(img, "N", (w - 31, 72), FONT, 0.5, (0, 0, 0), 2, cv2.LINE_AA)


def _legend(height: int, vrange: tuple, units: str, cmap: int | None, layer: str) -> np.ndarray:
    """A vertical colour bar (or class swatches for occupancy), 110 px wide."""
    leg = np.full((height, 110, 3), 255, np.uint8)
    if cmap is None:
        for k, (name, col) in enumerate((("free", (255, 255, 255)), ("obstacle", (20, 20, 20)),
                                         ("unknown", (150, 150, 150)))):
            y = 30 + 30 * k
            cv2.rectangle(leg, (8, y), (28, y + 20), col, -1)
            cv2.rectangle(leg, (8, y), (28, y + 20), (0, 0, 0), 1)
            cv2.putText(leg, name, (34, y + 15), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        return leg
    top, bot = 30, height - 30
    ramp = np.linspace(1, 0, max(bot - top, 2))[:, None]
    bar = cv2.applyColorMap((ramp * 255).astype(np.uint8), cmap)
    leg[top:bot, 10:35] = np.repeat(bar, 25, axis=1)[: bot - top]
    vmin, vmax = vrange
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(bot - frac * (bot - top))
        v = vmin + frac * (vmax - vmin)
        cv2.line(leg, (35, y), (40, y), (0, 0, 0), 1)
        cv2.putText(leg, f"{v:.2f}", (42, y + 4), FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    title = f"{layer} [{units}]" if units else layer
    cv2.putText(leg, title, (5, 18), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return leg


def render_layer(cm: CostMap, layer: str = "cost", trajectory: np.ndarray | None = None,
                 pairs: np.ndarray | None = None, max_px: int = 1400,
                 min_px: int = 500) -> np.ndarray:
    """A BGR image of one layer with scale bar, north arrow and legend.

    ``trajectory`` (N, 2+) world points drawn as a line (start green, end red); ``pairs``
    (M, 2, 2) start/goal world points drawn as arrows.
    """
    if layer not in LAYERS:
        raise ConfigError(f"unknown layer {layer!r} (choose from {', '.join(LAYERS)}, all)")
    nx, ny = cm.grid.shape
    scale = max(1, int(math.ceil(min_px / max(nx, ny))))
    big = max(nx, ny) * scale
    img, vrange, units, cmap = _colorize(cm, layer)
    img = cv2.resize(img, (nx * scale, ny * scale), interpolation=cv2.INTER_NEAREST)
    view = View(cm, scale)
    if trajectory is not None and len(trajectory) > 1:
        p = np.round(view.px(np.asarray(trajectory)[:, :2])).astype(np.int32)
        cv2.polylines(img, [p.reshape(-1, 1, 2)], False, (255, 255, 255), 4, cv2.LINE_AA)
        cv2.polylines(img, [p.reshape(-1, 1, 2)], False, (255, 120, 0), 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in p[0]), 7, (0, 200, 0), -1)
        cv2.circle(img, tuple(int(v) for v in p[-1]), 7, (0, 0, 230), -1)
    if pairs is not None and len(pairs):
        P = np.round(view.px(np.asarray(pairs)[..., :2])).astype(np.int32)
        for s, g in P:
            cv2.arrowedLine(img, tuple(int(v) for v in s), tuple(int(v) for v in g),
                            (255, 0, 255), 2, cv2.LINE_AA, tipLength=0.08)
            cv2.circle(img, tuple(int(v) for v in s), 4, (0, 200, 0), -1)
            cv2.drawMarker(img, tuple(int(v) for v in g), (0, 0, 255), cv2.MARKER_CROSS, 12, 2)
    if big > max_px:
        f = max_px / big
        img = cv2.resize(img, (int(img.shape[1] * f), int(img.shape[0] * f)),
                         interpolation=cv2.INTER_AREA)
        px_per_m = scale * f / cm.grid.resolution_m
    else:
        px_per_m = scale / cm.grid.resolution_m
    _draw_scale_bar(img, px_per_m)
    _north_arrow(img)
    return np.hstack([img, _legend(img.shape[0], vrange, units, cmap, layer)])


def titled(img: np.ndarray, title: str) -> np.ndarray:
    """``img`` under a white bar with ``title``, so that no title covers the image."""
    bar = np.full((30, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, title, (8, 21), FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([bar, img])


def render_panel(cm: CostMap, trajectory: np.ndarray | None = None, pairs=None,
                 max_px: int = 800) -> np.ndarray:
    """Every layer of the map in a labelled panel, two per row."""
    tiles = [titled(render_layer(cm, name, trajectory, pairs, max_px=max_px), name)
             for name in LAYERS if _LAYER_KEY.get(name, name) in cm.layers]
    h = max(t.shape[0] for t in tiles)
    w = max(t.shape[1] for t in tiles)
    tiles = [cv2.copyMakeBorder(t, 0, h - t.shape[0], 0, w - t.shape[1], cv2.BORDER_CONSTANT,
                                value=(255, 255, 255)) for t in tiles]
    if len(tiles) % 2:
        tiles.append(np.full_like(tiles[0], 255))
    return np.vstack([np.hstack(tiles[k:k + 2]) for k in range(0, len(tiles), 2)])


def render_esdf3d_slices(cm: CostMap, heights_m: list[float] | None = None,
                         max_px: int = 600) -> np.ndarray:
    """Horizontal slices of the 3-D ESDF at given heights (default: 4 evenly spaced)."""
    if cm.esdf3d is None:
        raise ConfigError("this map has no 3-D ESDF (build it with --esdf-3d)")
    sdf, origin, vm = cm.esdf3d, cm.esdf3d_origin, cm.esdf3d_voxel_m
    nz = sdf.shape[2]
    if heights_m is None:
        ks = np.linspace(0, nz - 1, 6)[1:-1].round().astype(int)
    else:
        ks = np.clip(np.round((np.asarray(heights_m) - origin[2]) / vm).astype(int), 0, nz - 1)
    from ipmap.costmap import Grid2D

    tiles = []
    for k in ks:
        sub = CostMap(Grid2D(origin[:2], vm, sdf.shape[:2]), {"esdf": sdf[:, :, k]})
        tiles.append(titled(render_layer(sub, "esdf", max_px=max_px),
                             f"3-D ESDF at z = {origin[2] + k * vm:.2f} m"))
    return np.hstack(tiles)


def write_png(path: Path | str, img: np.ndarray) -> None:
    """Write a PNG atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path, keep_suffix=True)
    if not cv2.imwrite(str(tmp), img):
        raise ConfigError(f"{path}: cannot write the image")
    os.replace(tmp, path)
