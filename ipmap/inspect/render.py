"""Top-down map images drawn with OpenCV, headless.

Every picture has a title line (source, cell size, map size), world-coordinate ticks in metres,
and, in the margins, a scale bar, a north arrow and a colour bar. The colour bar marks what
decides planning (the collision threshold on the cost, the robot radius on the ESDF) and says
when values beyond its ends are clipped. How each layer is coloured is one entry of
:data:`LAYER_STYLES`, so a new layer is one more entry.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from ipmap.atomic import replacing
from ipmap.dataset.goals import collision_cost
from ipmap.errors import ConfigError, setting
from ipmap.maps.costmap import FREE, OBSTACLE, UNKNOWN, CostMap, Grid2D

FONT = cv2.FONT_HERSHEY_SIMPLEX
WHITE, BLACK = (255, 255, 255), (0, 0, 0)
UNKNOWN_BGR, OBSTACLE_BGR, OFF_MAP_BGR = (150, 150, 150), (20, 20, 20), (225, 215, 205)
PATH_BGR, START_BGR, END_BGR = (255, 120, 0), (0, 200, 0), (0, 0, 230)
PAIR_BGR, GOAL_BGR = (200, 0, 200), (230, 230, 0)
TITLE_PX, LEFT_PX, BOTTOM_PX, LEGEND_PX = 30, 56, 66, 150


# -- colour scales -----------------------------------------------------------------------------
def nice_step(span: float, n: int = 5) -> float:
    """The 1-2-2.5-5 x 10^k step that divides ``span`` into about ``n`` parts."""
    raw = max(abs(span), 1e-12) / max(n, 1)
    exp = 10.0 ** math.floor(math.log10(raw))
    return next(m * exp for m in (1, 2, 2.5, 5, 10) if m * exp >= raw * (1 - 1e-9))


def nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """Round tick values (multiples of a 1-2-2.5-5 step) from at or below ``lo`` to at or above
    ``hi``."""
    if hi < lo:
        lo, hi = hi, lo
    step = nice_step(hi - lo if hi > lo else max(abs(lo), 1.0), n)
    a = math.floor(lo / step + 1e-9)
    b = math.ceil(hi / step - 1e-9)
    # Integer multiples, rounded, so that 0.1 + 0.2 prints as 0.3.
    return np.round(np.arange(a, max(b, a + 1) + 1) * step, 12)


def nice_ceil(v: float) -> float:
    """The smallest 1-1.5-2-2.5-3-4-5-6-8 x 10^k value at or above ``v`` (> 0)."""
    exp = 10.0 ** math.floor(math.log10(max(v, 1e-12)))
    return next(m * exp for m in (1, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10) if m * exp >= v * (1 - 1e-9))


def fmt(v: float) -> str:
    """A tick label: no trailing zeros, no '-0'."""
    s = f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return "0" if s in ("-0", "0.0", "-0.0") else s


@dataclass(frozen=True)
class LinearNorm:
    lo: float
    hi: float

    def __call__(self, v: np.ndarray | float) -> np.ndarray:
        v = _floats(v)
        return np.clip((v - v.dtype.type(self.lo)) / v.dtype.type(self.hi - self.lo), 0, 1)

    def ticks(self) -> np.ndarray:
        """The ends, then round values between them (labels too close to an end are
        dropped when drawn)."""
        t = nice_ticks(self.lo, self.hi)
        return np.concatenate([[self.lo, self.hi], t[(t > self.lo) & (t < self.hi)]])


@dataclass(frozen=True)
class ThresholdNorm:
    """Cost colours: 0 to the collision threshold linear over the first ``band`` of the colour
    range (robot radius and inflation, the values that decide collisions, get a third of the
    colours although they are a few percent of the values), then logarithmic to ``hi``. A
    small jump at the threshold draws the collision contour on the map."""

    threshold: float
    hi: float
    band: float = 0.32
    gap: float = 0.08

    def __call__(self, v: np.ndarray | float) -> np.ndarray:
        v = _floats(v)
        f = v.dtype.type
        t = f(self.threshold)
        below = f(self.band) * np.clip(v / t, 0, 1)
        lv = np.log(np.clip(v, t, f(self.hi)) / t) * f(1 / math.log(self.hi / self.threshold))
        return np.where(v <= t, below, f(self.band + self.gap) + f(1 - self.band - self.gap) * lv)

    def ticks(self) -> np.ndarray:
        t = self.threshold
        above = [m * 10.0**e for e in range(-3, 6) for m in (1, 2, 5)]
        return np.array(
            [0.0, t / 2, t] + [v for v in above if t * 1.5 < v < self.hi * 0.9] + [self.hi]
        )


def _floats(v: np.ndarray | float) -> np.ndarray:
    """float32 arrays stay float32 (a map layer: half the memory traffic), others float64."""
    v = np.asarray(v)
    return v if v.dtype == np.float32 else v.astype(np.float64)


@cache
def lut(cmap: int, reverse: bool = False) -> np.ndarray:
    """(256, 3) BGR colours of an OpenCV colour map, optionally reversed."""
    out = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cmap)[:, 0]
    out = np.ascontiguousarray(out[::-1] if reverse else out)
    out.setflags(write=False)
    return out


def colours(lut_bgr: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """BGR colours of fractions in [0, 1] (NaN: undefined) by one table look-up."""
    frac = np.asarray(frac)
    idx = np.nan_to_num(np.clip(frac * frac.dtype.type(255) + frac.dtype.type(0.5), 0, 255))
    idx = idx.astype(np.uint8)
    if idx.ndim == 2:  # OpenCV's own look-up is much faster than numpy's gather on images
        return cv2.applyColorMap(idx, np.ascontiguousarray(lut_bgr[:, None, :]))
    return lut_bgr[idx]


def _cost_marks(cm: CostMap) -> list[tuple[float, str]]:
    return [(collision_cost(cm), "collision")]


def _esdf_marks(cm: CostMap) -> list[tuple[float, str]]:
    r = cm.setting("cost", "robot_radius_m")
    return [(0.0, "edge")] + ([(float(r), "radius")] if r else [])


def _slope_marks(cm: CostMap) -> list[tuple[float, str]]:
    v = cm.setting("terrain", "max_slope_rad")
    return [(float(v), "max slope")] if v else []


def _step_marks(cm: CostMap) -> list[tuple[float, str]]:
    v = cm.setting("terrain", "max_step_m")
    return [(float(v), "max step")] if v else []


@dataclass(frozen=True)
class LayerStyle:
    """How one layer is coloured.

    ``range``: ``data`` (nice round values around the 1st-99th percentile of the data),
    ``fixed`` (``limits``) or ``threshold`` (cost: 0 to the 99.5th percentile rounded up, with
    :class:`ThresholdNorm` about the collision threshold of the first mark). Values beyond the
    shown range are clipped and the colour bar says so.
    """

    key: str
    """CostMap layer name."""
    units: str = ""
    cmap: int = cv2.COLORMAP_VIRIDIS
    reverse: bool = False
    range: str = "data"
    limits: tuple[float, float] | None = None
    ground_only: bool = False
    """Colour only observed free (ground) cells, and take the range from them: the layer is
    meaningless elsewhere (unknown and obstacle cells are drawn as in the occupancy layer)."""
    marks: Callable[[CostMap], list[tuple[float, str]]] | None = None
    """Values marked on the colour bar (value, label)."""
    classes: tuple[tuple[int, str, tuple[int, int, int]], ...] | None = None
    """Categorical layers: (value, name, BGR) per class, drawn as swatches."""


LAYER_STYLES: dict[str, LayerStyle] = {
    "cost": LayerStyle(
        "cost", "", cv2.COLORMAP_INFERNO, reverse=True, range="threshold", marks=_cost_marks
    ),
    "esdf": LayerStyle(
        "esdf", "m", cv2.COLORMAP_TURBO, range="fixed", limits=(-0.5, 3.0), marks=_esdf_marks
    ),
    "occupancy": LayerStyle(
        "occupancy",
        classes=(
            (FREE, "free", WHITE),
            (OBSTACLE, "obstacle", OBSTACLE_BGR),
            (UNKNOWN, "unknown", UNKNOWN_BGR),
        ),
    ),
    "height": LayerStyle("ground_height", "m", cv2.COLORMAP_VIRIDIS, ground_only=True),
    "slope": LayerStyle(
        "slope",
        "rad",
        cv2.COLORMAP_VIRIDIS,
        range="fixed",
        limits=(0.0, 0.7),
        ground_only=True,
        marks=_slope_marks,
    ),
    "step": LayerStyle(
        "step",
        "m",
        cv2.COLORMAP_VIRIDIS,
        range="fixed",
        limits=(0.0, 0.4),
        ground_only=True,
        marks=_step_marks,
    ),
    "traversable": LayerStyle(
        "traversable", classes=((0, "not traversable", OBSTACLE_BGR), (1, "traversable", WHITE))
    ),
}
LAYERS = tuple(LAYER_STYLES)


@dataclass
class Scale:
    """A layer's colour scale as drawn: what the colour bar shows and what it leaves out."""

    style: LayerStyle
    norm: LinearNorm | ThresholdNorm | None = None
    data_min: float = math.nan
    data_max: float = math.nan
    """Extremes of the coloured cells."""
    constant: float | None = None
    """The single value of a layer without variation (no colour bar, one swatch)."""
    note: str = ""
    marks: list[tuple[float, str]] = field(default_factory=list)
    swatches: list[tuple[str, tuple[int, int, int]]] = field(default_factory=list)

    @property
    def colour_norm(self) -> LinearNorm | ThresholdNorm:
        """The norm of a layer drawn with a colour scale (not a categorical one)."""
        if self.norm is None:
            raise ValueError(f"layer {self.style.key!r} has no colour scale")
        return self.norm

    @property
    def lo(self) -> float:
        norm = self.colour_norm
        return 0.0 if isinstance(norm, ThresholdNorm) else norm.lo

    @property
    def hi(self) -> float:
        return self.colour_norm.hi

    # Values beyond an end by less than 1 % of the range get the end colour anyway (256
    # colours): no clip mark for those.
    @property
    def clipped_high(self) -> bool:
        return self.norm is not None and self.data_max > self.hi + 0.01 * (self.hi - self.lo)

    @property
    def clipped_low(self) -> bool:
        return self.norm is not None and self.data_min < self.lo - 0.01 * (self.hi - self.lo)

    @property
    def over_label(self) -> str | None:
        return f"> {fmt(self.hi)}" if self.clipped_high else None

    @property
    def under_label(self) -> str | None:
        return f"< {fmt(self.lo)}" if self.clipped_low else None

    def bgr(self, values: np.ndarray | float) -> np.ndarray:
        return colours(lut(self.style.cmap, self.style.reverse), self.colour_norm(values))


def layer_array(cm: CostMap, layer: str) -> np.ndarray:
    return cm.layer(LAYER_STYLES[layer].key)


def layer_scale(
    cm: CostMap,
    layer: str,
    limits: tuple[float, float] | None = None,
    threshold: float | None = None,
) -> Scale:
    """The colour scale of ``layer`` on ``cm``. ``limits`` overrides the range (a figure of
    several maps passes one for all); ``threshold`` the collision threshold of the cost."""
    style = _style(layer)
    sc = Scale(style)
    if style.classes is not None:
        return sc
    arr = _floats(layer_array(cm, layer))
    ok = np.isfinite(arr)
    if style.ground_only and "occupancy" in cm.layers:
        occ = cm.layer("occupancy")
        ground = ok & (occ == FREE)
        ok = ground if ground.any() else ok
        sc.swatches += [
            (name, bgr)
            for code, name, bgr in (
                (UNKNOWN, "unknown", UNKNOWN_BGR),
                (OBSTACLE, "obstacle", OBSTACLE_BGR),
            )
            if (occ == code).any()
        ]
    vals = arr[ok]
    if (~np.isfinite(arr)).any():
        sc.swatches.append(("off map", OFF_MAP_BGR))
    if vals.size:
        sc.data_min, sc.data_max = float(vals.min()), float(vals.max())
    sc.marks = list(style.marks(cm)) if style.marks else []
    if style.range == "threshold":
        t = threshold if threshold is not None else (sc.marks[0][0] if sc.marks else 1.0)
        t = max(float(t), 1e-6)
        sc.marks = [(t, sc.marks[0][1] if sc.marks else "threshold")] + sc.marks[1:]
        if limits is not None:
            hi = limits[1]
        else:
            hi = nice_ceil(float(np.percentile(vals, 99.5))) if vals.size else 1.0
        sc.norm = ThresholdNorm(t, max(hi, 2 * t))
        return sc
    if limits is not None:
        lo, hi = limits
    elif style.range == "fixed":
        assert style.limits is not None, f"{style.key}: a fixed range needs limits"
        lo, hi = style.limits
    elif vals.size:
        p_lo, p_hi = np.percentile(vals, [1, 99])
        if p_hi - p_lo < 1e-3 * max(1.0, abs(p_hi)) and sc.data_max - sc.data_min < 1e-3:
            sc.constant = float(np.median(vals))
            if cm.setting("terrain", "mode") == "absolute" and layer == "height":
                sc.note = "absolute terrain: flat"
            sc.norm = LinearNorm(sc.constant - 0.5, sc.constant + 0.5)
            return sc
        # Snapped to a hundredth of the span first, so that -0.0003 gives a range from 0.
        unit = (p_hi - p_lo) / 100 if p_hi > p_lo else 1.0
        ticks = nice_ticks(round(p_lo / unit) * unit, round(p_hi / unit) * unit)
        lo, hi = float(ticks[0]), float(ticks[-1])
    else:
        lo, hi = 0.0, 1.0
    sc.norm = LinearNorm(lo, hi if hi > lo else lo + 1e-6)
    return sc


def _style(layer: str) -> LayerStyle:
    if layer not in LAYER_STYLES:
        raise ConfigError(f"unknown layer {layer!r} (choose from {', '.join(LAYER_STYLES)}, all)")
    return LAYER_STYLES[layer]


def _to_image(arr: np.ndarray) -> np.ndarray:
    """[ix, iy] array -> image rows (north up)."""
    return np.ascontiguousarray(arr.T[::-1])


def _solid(h: int, w: int, bgr: tuple[int, int, int]) -> np.ndarray:
    """An h x w image of one colour: one row, repeated (numpy broadcasting a colour over an
    image took 2 ms for 530 x 530 pixels, this 0.06)."""
    return np.repeat(np.tile(np.array(bgr, np.uint8), (1, w, 1)), h, axis=0)


def _paint(img: np.ndarray, mask: np.ndarray, bgr: tuple[int, int, int]) -> None:
    """``img[mask] = bgr`` in place, by OpenCV's masked copy: numpy's boolean indexing of a
    colour image (or a broadcast masked copy) took 3-7 ms a layer, most of the preview's
    time; this takes 0.3."""
    solid = _solid(img.shape[0], img.shape[1], bgr)
    out = cv2.copyTo(solid, np.ascontiguousarray(mask).view(np.uint8), img)
    assert out is img or np.shares_memory(out, img), "OpenCV wrote the copy elsewhere"


def _class_colours(arr: np.ndarray, classes) -> np.ndarray:
    """BGR image of a categorical layer: each class code's colour, others off-map; by one
    table look-up where the codes are small integers."""
    if arr.dtype.kind in "iub" and arr.dtype.itemsize == 1:
        table = np.empty((256, 3), np.uint8)
        table[:] = OFF_MAP_BGR
        lo, hi = (
            (0, 1) if arr.dtype == np.bool_ else (np.iinfo(arr.dtype).min, np.iinfo(arr.dtype).max)
        )
        for code, _, bgr in reversed(classes):  # the first class listed wins, as below
            if lo <= code <= hi:  # a code the cells can hold
                table[np.array(code).astype(arr.dtype).view(np.uint8)] = bgr
        return cv2.LUT(cv2.merge([arr.view(np.uint8)] * 3), table[None])
    img = _solid(arr.shape[0], arr.shape[1], OFF_MAP_BGR)
    for code, _, bgr in classes:
        _paint(img, arr == code, bgr)
    return img


def colorize(cm: CostMap, layer: str, scale: Scale) -> np.ndarray:
    """BGR image of a layer, one pixel per cell, rows north up."""
    style = scale.style
    arr = _to_image(layer_array(cm, layer))
    if style.classes is not None:
        return _class_colours(arr, style.classes)
    a = arr if arr.dtype == np.float32 else arr.astype(np.float64)
    img = np.ascontiguousarray(scale.bgr(a), dtype=np.uint8)
    finite = np.isfinite(a)
    if not finite.all():
        _paint(img, ~finite, OFF_MAP_BGR)
    if style.ground_only and "occupancy" in cm.layers:
        occ = _to_image(cm.layer("occupancy"))
        _paint(img, occ == UNKNOWN, UNKNOWN_BGR)
        _paint(img, occ == OBSTACLE, OBSTACLE_BGR)
    return img


# -- geometry ----------------------------------------------------------------------------------
class View:
    """Maps world (x, y) to pixels of a rendered map (north = +y up, east = +x right);
    ``scale`` pixels per cell, any positive number."""

    def __init__(self, cm: CostMap, scale: float) -> None:
        self.cm, self.scale = cm, float(scale)
        self.w = int(round(cm.grid.shape[0] * self.scale))
        self.h = int(round(cm.grid.shape[1] * self.scale))

    @property
    def px_per_m(self) -> float:
        return self.scale / self.cm.grid.resolution_m

    def px(self, xy: np.ndarray) -> np.ndarray:
        c = self.cm.grid.world_to_cell(np.asarray(xy, float))
        u = (c[..., 0] + 0.5) * self.scale
        v = self.h - (c[..., 1] + 0.5) * self.scale
        return np.stack([u, v], -1)


def cell_scale(shape: tuple[int, int], max_px: int, min_px: int) -> float:
    """Pixels per cell: whole-number enlargement up to ``min_px``, reduction to ``max_px``."""
    big = max(shape)
    s = float(max(1, math.ceil(min_px / big)))
    return max_px / big if big * s > max_px else s


def crop_window(cm: CostMap, centre_xy: np.ndarray, half_m: float) -> CostMap:
    """The square of side ``2 half_m`` around ``centre_xy``, always the same number of cells:
    beyond the map the layers are NaN (drawn as "off map"), so that crops of one figure share
    one scale."""
    g = cm.grid
    n = max(2, int(math.ceil(2 * half_m / g.resolution_m)))
    i0 = np.rint(g.world_to_cell(np.asarray(centre_xy, float)[:2]) - n / 2).astype(int)
    src0 = np.clip(i0, 0, g.shape)
    src1 = np.clip(i0 + n, 0, g.shape)
    layers = {}
    for k, v in cm.layers.items():
        out = np.full((n, n), UNKNOWN if k == "occupancy" else np.nan, np.float32)
        if (src1 > src0).all():
            out[src0[0] - i0[0] : src1[0] - i0[0], src0[1] - i0[1] : src1[1] - i0[1]] = v[
                src0[0] : src1[0], src0[1] : src1[1]
            ]
        layers[k] = out.astype(v.dtype) if k == "occupancy" else out
    grid = Grid2D(g.origin_xy + i0 * g.resolution_m, g.resolution_m, (n, n))
    return CostMap(grid, layers, frame=cm.frame, metadata=cm.metadata)


# -- drawing -----------------------------------------------------------------------------------
def _text(
    img: np.ndarray,
    s: str,
    org: tuple[int, int],
    size: float = 0.42,
    colour=BLACK,
    thick: int = 1,
    align: str = "left",
) -> None:
    (w, _), _ = cv2.getTextSize(s, FONT, size, thick)
    x = org[0] - (w if align == "right" else w // 2 if align == "centre" else 0)
    cv2.putText(img, s, (int(x), int(org[1])), FONT, size, colour, thick, cv2.LINE_AA)


def _fit_text(s: str, width: int, size: float) -> float:
    w = cv2.getTextSize(s, FONT, size, 1)[0][0]
    return size if w <= width else max(0.3, size * width / w)


def describe(cm: CostMap, short: bool = False) -> str:
    """Title line: where the map comes from, its cell size and size (``short``: without the
    source's path)."""
    src = cm.metadata.get("source") or {}
    where = src.get("path") or src.get("name") or ""
    if where:
        parts = Path(str(where)).parts
        where = os.path.join(*parts[-2:]) if len(parts) > 2 else str(where)
    kind = src.get("kind", "")
    source = " ".join(s for s in (kind, "" if short else where) if s) or "unknown source"
    model = cm.setting("cost", "model")
    nx, ny = cm.grid.shape
    ex, ey = cm.grid.extent_m
    return (
        f"source: {source}{f' | {model} cost model' if model else ''} | "
        f"{cm.resolution_m:g} m cells | {nx} x {ny} cells = {ex:.1f} x {ey:.1f} m"
    )


def _draw_overlays(
    img: np.ndarray, view: View, trajectory, pairs, path_ends: bool = True
) -> list[str]:
    """Draws the path and the start/goal pairs; returns what was drawn, for the key."""
    drawn = []
    if pairs is not None and len(pairs):
        P = np.round(view.px(np.asarray(pairs)[..., :2])).astype(np.int32)
        cv2.polylines(img, list(P.reshape(-1, 2, 1, 2)), False, WHITE, 3, cv2.LINE_AA)
        cv2.polylines(img, list(P.reshape(-1, 2, 1, 2)), False, PAIR_BGR, 1, cv2.LINE_AA)
        for g in P[:, 1]:
            _goal_marker(img, tuple(int(v) for v in g))
        for s, _ in P:
            cv2.circle(img, tuple(int(v) for v in s), 4, BLACK, -1, cv2.LINE_AA)
            cv2.circle(img, tuple(int(v) for v in s), 3, START_BGR, -1)
        drawn.append("pairs")
    if trajectory is not None and len(trajectory) > 1:
        p = np.round(view.px(np.asarray(trajectory)[:, :2])).astype(np.int32).reshape(-1, 1, 2)
        if pairs is None:
            cv2.polylines(img, [p], False, WHITE, 4, cv2.LINE_AA)
        cv2.polylines(img, [p], False, PATH_BGR, 2 if pairs is None else 1, cv2.LINE_AA)
        if path_ends:
            s, e = tuple(int(v) for v in p[0, 0]), tuple(int(v) for v in p[-1, 0])
            # End first and larger, start on top: on a closed loop both stay visible.
            _end_marker(img, e)
            _start_marker(img, s)
        drawn.append("trajectory" if path_ends else "path")
    return drawn


def _start_marker(img, c, r: int = 6) -> None:
    cv2.circle(img, c, r + 2, WHITE, -1, cv2.LINE_AA)
    cv2.circle(img, c, r, START_BGR, -1)


def _end_marker(img, c, h: int = 9) -> None:
    cv2.rectangle(img, (c[0] - h - 2, c[1] - h - 2), (c[0] + h + 2, c[1] + h + 2), WHITE, -1)
    cv2.rectangle(img, (c[0] - h, c[1] - h), (c[0] + h, c[1] + h), END_BGR, -1)


def _goal_marker(img, c, h: int = 5) -> None:
    for col, t in ((BLACK, 4), (GOAL_BGR, 2)):
        cv2.line(img, (c[0] - h, c[1] - h), (c[0] + h, c[1] + h), col, t, cv2.LINE_AA)
        cv2.line(img, (c[0] - h, c[1] + h), (c[0] + h, c[1] - h), col, t, cv2.LINE_AA)


def _axes(canvas: np.ndarray, view: View, x0: int, y0: int) -> None:
    """World-coordinate ticks (metres) along the bottom and left edges of the map at
    (x0, y0)."""
    g = view.cm.grid
    ppm = view.px_per_m
    left = g.origin_xy[0] - g.resolution_m / 2
    bottom = g.origin_xy[1] - g.resolution_m / 2
    ex, ey = g.extent_m
    cv2.rectangle(canvas, (x0 - 1, y0 - 1), (x0 + view.w, y0 + view.h), BLACK, 1)
    for x in nice_ticks(left, left + ex, max(3, view.w // 70)):
        u = x0 + int(round((x - left) * ppm))
        if x0 <= u <= x0 + view.w:
            cv2.line(canvas, (u, y0 + view.h), (u, y0 + view.h + 5), BLACK, 1)
            _text(canvas, fmt(x), (u, y0 + view.h + 18), 0.4, align="centre")
    for y in nice_ticks(bottom, bottom + ey, max(3, view.h // 70)):
        v = y0 + view.h - int(round((y - bottom) * ppm))
        if y0 + 24 <= v <= y0 + view.h:
            cv2.line(canvas, (x0 - 5, v), (x0 - 1, v), BLACK, 1)
            _text(canvas, fmt(y), (x0 - 8, v + 4), 0.4, align="right")
    _text(canvas, "x [m]", (x0 + view.w, y0 + view.h + 34), 0.4, align="right")
    _text(canvas, "y [m]", (x0 - 8, y0 + 12), 0.4, align="right")


def _scale_bar(canvas: np.ndarray, px_per_m: float, x0: int, y0: int, width: int) -> int:
    """A scale bar starting at (x0, y0); returns its right end."""
    # The longest 1-2-5 length up to a quarter of the map's width.
    target = width / 4 / px_per_m
    exp = 10.0 ** math.floor(math.log10(max(target, 1e-9)))
    length_m = max(m * exp for m in (1, 2, 5) if m * exp <= target * (1 + 1e-9))
    L = int(round(length_m * px_per_m))
    cv2.line(canvas, (x0, y0), (x0 + L, y0), BLACK, 3)
    for x in (x0, x0 + L):
        cv2.line(canvas, (x, y0 - 6), (x, y0 + 6), BLACK, 2)
    _text(canvas, f"{fmt(length_m)} m", (x0 + L + 6, y0 + 5), 0.45)
    return x0 + L + 6 + cv2.getTextSize(f"{fmt(length_m)} m", FONT, 0.45, 1)[0][0]


def _key(canvas: np.ndarray, drawn: list[str], x: int, y: int, x_min: int, x_max: int) -> int:
    """What the markers mean, from (x, y), wrapping to ``x_min`` at ``x_max``; returns the
    baseline of the last line."""
    items = []
    if "trajectory" in drawn:
        items += [
            ("line", PATH_BGR, "path"),
            ("start", START_BGR, "start"),
            ("end", END_BGR, "end"),
        ]
    if "path" in drawn:
        items += [("line", PATH_BGR, "path")]
    if "pairs" in drawn:
        items += [("pair", PAIR_BGR, "sample start"), ("goal", GOAL_BGR, "goal")]
    for kind, _col, label in items:
        w = 22 + cv2.getTextSize(label, FONT, 0.4, 1)[0][0] + 12
        if x + w > x_max:
            x, y = x_min, y + 18
        c = (x + 8, y - 4)
        if kind == "line":
            cv2.line(canvas, (x, c[1]), (x + 16, c[1]), PATH_BGR, 2, cv2.LINE_AA)
        elif kind == "start":
            _start_marker(canvas, c, 5)
        elif kind == "end":
            _end_marker(canvas, c, 5)
        elif kind == "pair":
            cv2.line(canvas, (x, c[1]), (x + 16, c[1]), PAIR_BGR, 1, cv2.LINE_AA)
            cv2.circle(canvas, (x + 2, c[1]), 4, BLACK, -1, cv2.LINE_AA)
            cv2.circle(canvas, (x + 2, c[1]), 3, START_BGR, -1)
        else:
            _goal_marker(canvas, c, 5)
        _text(canvas, label, (x + 22, y), 0.4)
        x += w
    return y


def _north_arrow(img: np.ndarray, x: int, y: int) -> None:
    """A north arrow with its "N" whose tip is at (x, y)."""
    cv2.arrowedLine(img, (x, y + 34), (x, y), BLACK, 2, cv2.LINE_AA, tipLength=0.35)
    _text(img, "N", (x + 8, y + 14), 0.55, thick=2)


def legend(height: int, scale: Scale, layer: str, north: bool = True) -> np.ndarray:
    """The right-hand column: north arrow, then the colour bar (or class swatches)."""
    leg = np.full((height, LEGEND_PX, 3), 255, np.uint8)
    if north:
        _north_arrow(leg, 18, 6)
    style = scale.style
    title = f"{layer} [{style.units}]" if style.units else layer
    _text(leg, title, (8, 62), _fit_text(title, LEGEND_PX - 12, 0.5))
    y = 84
    if style.classes is not None:
        for _, name, col in style.classes:
            _swatch(leg, y, name, col)
            y += 28
        return leg
    if scale.constant is not None:
        _swatch(
            leg,
            y,
            f"{fmt(scale.constant)} {style.units} everywhere",
            tuple(int(c) for c in scale.bgr(scale.constant)),
        )
        if scale.note:
            _text(leg, f"({scale.note})", (8, y + 38), 0.38)
        y += 60
        for name, col in scale.swatches:
            _swatch(leg, y, name, col)
            y += 28
        return leg
    x0, x1 = 10, 32
    top = y + (18 if scale.clipped_high else 0)
    bot = height - 12 - 26 * len(scale.swatches) - (18 if scale.clipped_low else 0)
    bot = min(max(bot, top + 40), height - 2)  # a short column: the swatches may overlap
    n = bot - top
    frac = np.linspace(1.0, 0.0, n)
    if isinstance(scale.norm, ThresholdNorm):
        # The bar draws the values it labels: the jump at the threshold shows on it too.
        vals = np.interp(
            frac, scale.norm(np.linspace(0, scale.hi, 4096)), np.linspace(0, scale.hi, 4096)
        )
        frac = scale.norm(vals)
    bar = colours(lut(style.cmap, style.reverse), frac)
    leg[top:bot, x0:x1] = bar[:, None, :]
    cv2.rectangle(leg, (x0 - 1, top - 1), (x1, bot), BLACK, 1)

    def y_of(v: float) -> int:
        return int(round(bot - 1 - float(scale.colour_norm(v)) * (n - 1)))

    if scale.clipped_high:
        tip = [(x0 - 1, top - 2), (x1, top - 2), ((x0 + x1) // 2, top - 16)]
        cv2.fillPoly(leg, [np.array(tip)], tuple(int(c) for c in bar[0]))
        cv2.polylines(leg, [np.array(tip)], True, BLACK, 1)
        _text(leg, f"{scale.over_label} (max {fmt(scale.data_max)})", (x1 + 6, top + 2), 0.38)
    if scale.clipped_low:
        tip = [(x0 - 1, bot + 1), (x1, bot + 1), ((x0 + x1) // 2, bot + 15)]
        cv2.fillPoly(leg, [np.array(tip)], tuple(int(c) for c in bar[-1]))
        cv2.polylines(leg, [np.array(tip)], True, BLACK, 1)
        _text(leg, f"{scale.under_label} (min {fmt(scale.data_min)})", (x1 + 6, bot + 4), 0.38)
    used: list[int] = []
    for v, label in scale.marks:
        if not scale.lo <= v <= scale.hi:
            continue
        yy = y_of(v)
        cv2.line(leg, (x0 - 6, yy), (x1 + 6, yy), WHITE, 3)
        cv2.line(leg, (x0 - 6, yy), (x1 + 6, yy), BLACK, 1)
        _text(leg, f"{fmt(v)} {label}", (x1 + 9, yy + 4), 0.4, thick=2)
        used.append(yy)
    for v in scale.colour_norm.ticks():
        if (scale.clipped_high and v >= scale.hi) or (scale.clipped_low and v <= scale.lo):
            continue  # the clip label names this end
        yy = y_of(float(v))
        if any(abs(yy - u) < 14 for u in used):
            continue
        cv2.line(leg, (x1, yy), (x1 + 5, yy), BLACK, 1)
        _text(leg, fmt(float(v)), (x1 + 8, yy + 4), 0.4)
        used.append(yy)
    y = bot + 12 + (18 if scale.clipped_low else 0)
    for name, col in scale.swatches:
        _swatch(leg, y, name, col)
        y += 26
    return leg


def _swatch(leg: np.ndarray, y: int, name: str, col) -> None:
    cv2.rectangle(leg, (10, y), (30, y + 18), col, -1)
    cv2.rectangle(leg, (10, y), (30, y + 18), BLACK, 1)
    _text(leg, name, (36, y + 14), 0.4)


def render_layer(
    cm: CostMap,
    layer: str = "cost",
    trajectory: np.ndarray | None = None,
    pairs: np.ndarray | None = None,
    max_px: int = 1400,
    min_px: int = 500,
    title: str | None = None,
    limits: tuple[float, float] | None = None,
    threshold: float | None = None,
    path_ends: bool = True,
) -> np.ndarray:
    """A BGR image of one layer: a title line (default: :func:`describe`), the map with
    world-coordinate ticks, a scale bar, a key to the markers, a north arrow and a colour bar.

    ``trajectory`` (N, 2+) world points drawn as a line (start: green disc, end: red square);
    ``pairs`` (M, 2, 2+) start/goal world points drawn as thin lines, green start dots and
    cross goals. ``max_px``/``min_px`` bound the map's longer side; ``limits`` and
    ``threshold`` override the colour range and the cost's collision threshold;
    ``path_ends=False`` draws the trajectory without start and end markers.
    """
    scale = layer_scale(cm, layer, limits, threshold)
    cells = colorize(cm, layer, scale)
    s = cell_scale(cm.grid.shape, max_px, min_px)
    view = View(cm, s)
    interp = cv2.INTER_NEAREST if s >= 1 else cv2.INTER_AREA
    img = cv2.resize(cells, (view.w, view.h), interpolation=interp)
    drawn = _draw_overlays(img, view, trajectory, pairs, path_ends)
    H = max(TITLE_PX + view.h + BOTTOM_PX, TITLE_PX + 260)
    W = LEFT_PX + view.w + LEGEND_PX
    canvas = np.full((H + 54, W, 3), 255, np.uint8)
    canvas[TITLE_PX : TITLE_PX + view.h, LEFT_PX : LEFT_PX + view.w] = img
    _axes(canvas, view, LEFT_PX, TITLE_PX)
    if title is None:
        title = f"{layer}: {describe(cm)}"
        if _fit_text(title, W - 16, 0.5) < 0.42:
            title = f"{layer}: {describe(cm, short=True)}"
    titled_line(canvas, title)
    yb = TITLE_PX + view.h + 50
    right = _scale_bar(canvas, view.px_per_m, LEFT_PX, yb, view.w)
    if drawn:
        end = _key(canvas, drawn, right + 20, yb + 5, LEFT_PX, LEFT_PX + view.w)
        H = max(H, end + 10)
    canvas = canvas[:H]
    leg_h = H - TITLE_PX
    canvas[TITLE_PX:, LEFT_PX + view.w :] = legend(leg_h, scale, layer)
    return canvas


def titled_line(img: np.ndarray, title: str) -> None:
    """Writes ``title`` into the top ``TITLE_PX`` rows of ``img``."""
    _text(img, title, (8, 20), _fit_text(title, img.shape[1] - 16, 0.5))


#: The height of the white bar :func:`titled` puts above an image.
TITLE_BAR_PX = 30


def _title_bar(bar: np.ndarray, title: str) -> None:
    """Writes ``title`` into ``bar``, a white strip ``TITLE_BAR_PX`` high."""
    _text(bar, title, (8, 21), _fit_text(title, bar.shape[1] - 16, 0.6), thick=1)


def titled(img: np.ndarray, title: str) -> np.ndarray:
    """``img`` under a white bar with ``title``, so that no title covers the image."""
    bar = np.full((TITLE_BAR_PX, img.shape[1], 3), 255, np.uint8)
    _title_bar(bar, title)
    return np.vstack([bar, img])


def pad_to(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """``img`` padded with white to ``h`` x ``w`` (bottom and right)."""
    return cv2.copyMakeBorder(
        img, 0, h - img.shape[0], 0, w - img.shape[1], cv2.BORDER_CONSTANT, value=WHITE
    )


def render_panel(
    cm: CostMap, trajectory: np.ndarray | None = None, pairs=None, max_px: int = 800
) -> np.ndarray:
    """Every layer the map has, two per row, under one title line."""
    names = [n for n, st in LAYER_STYLES.items() if st.key in cm.layers]
    model = cm.setting("cost", "model")
    tiles = [
        render_layer(
            cm,
            name,
            trajectory,
            pairs,
            max_px=max_px,
            title=f"{name} ({model} model)" if name == "cost" and model else name,
        )
        for name in names
    ]
    h = max(t.shape[0] for t in tiles)
    w = max(t.shape[1] for t in tiles)
    # One white canvas with the tiles pasted in, not padded tiles stacked into rows, a grid
    # and a titled copy of it: each of those was a fresh 11 MB image to write (and to fault
    # in), a third of the first preview's time.
    rows = (len(tiles) + 1) // 2
    canvas = np.full((TITLE_BAR_PX + rows * h, 2 * w, 3), 255, np.uint8)
    for k, t in enumerate(tiles):
        y, x = TITLE_BAR_PX + (k // 2) * h, (k % 2) * w
        canvas[y : y + t.shape[0], x : x + t.shape[1]] = t
    _title_bar(canvas[:TITLE_BAR_PX], describe(cm))
    return canvas


def render_esdf3d_slices(
    cm: CostMap, heights_m: list[float] | None = None, max_px: int = 600
) -> np.ndarray:
    """Horizontal slices of the 3-D ESDF at given heights (default: 4 evenly spaced)."""
    if cm.esdf3d is None:
        raise ConfigError(f"this map has no 3-D ESDF (build it with {setting('esdf_3d', True)})")
    sdf, origin, vm = cm.esdf3d, cm.esdf3d_origin, cm.esdf3d_voxel_m
    assert origin is not None and vm is not None, "a 3-D ESDF comes with its origin and voxel"
    nz = sdf.shape[2]
    if heights_m is None:
        ks = np.linspace(0, nz - 1, 6)[1:-1].round().astype(int)
    else:
        ks = np.clip(np.round((np.asarray(heights_m) - origin[2]) / vm).astype(int), 0, nz - 1)
    tiles = []
    for k in ks:
        sub = CostMap(
            Grid2D(origin[:2], vm, sdf.shape[:2]), {"esdf": sdf[:, :, k]}, metadata=cm.metadata
        )
        tiles.append(
            render_layer(
                sub, "esdf", max_px=max_px, title=f"3-D ESDF at z = {origin[2] + k * vm:.2f} m"
            )
        )
    h = max(t.shape[0] for t in tiles)
    return titled(np.hstack([pad_to(t, h, t.shape[1]) for t in tiles]), describe(cm))


def write_png(path: Path | str, img: np.ndarray) -> None:
    """Write a PNG atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path, keep_suffix=True) as tmp:  # a full disk leaves a partial file
        if not cv2.imwrite(str(tmp), img):
            raise ConfigError(f"{path}: cannot write the image (disk full or not writable?)")
