"""A built-in synthetic scene with exactly known geometry, ray-cast with Open3D.

A walled "garage" of boxes and pillars on flat ground (or a ramp), a robot driving a loop
through it, and a forward-looking depth camera. Frames are written in iPlanner's
CollectedData layout, and the primitives in ``scene.json``, so every later stage can be
tested against analytic truth.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ipmap.formats.iplanner_text import write_pose_files, write_text_atomic
from ipmap.geometry.camera import Camera

#: iPlanner's simulated camera: 640x360, fx = fy = 205.47.
DEMO_CAMERA = Camera(640, 360, 205.4696, 205.4696, 320.5, 180.5, 0.001)


@dataclass
class Box:
    """Axis-aligned box, world frame, metres."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    label: str = "box"


@dataclass
class Cylinder:
    """Vertical cylinder."""

    x: float
    y: float
    radius: float
    z_lo: float
    z_hi: float
    label: str = "pillar"


@dataclass
class Wedge:
    """A ramp solid: x in [x0, x1], y in [y0, y1], from z_lo up to a top that rises linearly
    from z_lo + h0 at x0 to z_lo + h1 at x1 (vertical sides: drop-offs)."""

    x0: float
    x1: float
    y0: float
    y1: float
    z_lo: float
    h0: float
    h1: float
    label: str = "ramp"

    def top(self, x: np.ndarray) -> np.ndarray:
        f = np.clip((np.asarray(x, dtype=np.float64) - self.x0) / (self.x1 - self.x0), 0, 1)
        return self.z_lo + self.h0 + f * (self.h1 - self.h0)

    def contains_xy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (x >= self.x0) & (x <= self.x1) & (y >= self.y0) & (y <= self.y1)


#: Box labels whose tops a robot drives on (they are part of the support surface).
DRIVABLE = ("platform", "stair")


@dataclass
class SceneSpec:
    """Primitives of a synthetic scene plus its ground and robot path."""

    boxes: list[Box] = field(default_factory=list)
    cylinders: list[Cylinder] = field(default_factory=list)
    half_extent_m: float = 12.0
    """Walls stand at +-half_extent (x and y)."""
    ramp: tuple[float, float, float] | None = None
    """(x_start, x_end, slope): ground rises linearly over x in [start, end], flat after."""
    path_radii_m: tuple[float, float] = (7.0, 5.0)
    """Semi-axes of the elliptical robot path about the origin."""
    base_height_m: float = 0.5
    """Robot base frame height above the ground."""
    camera_offset_m: tuple[float, float, float] = (0.3, 0.0, 0.4)
    """Optical centre in the base frame."""
    camera_pitch_deg: float = 10.0
    """Downward pitch of the camera."""
    seed: int = 0
    floor_z: float = 0.0
    """Height of the floor in the world frame (odometry whose z = 0 is not the floor)."""
    wedges: list[Wedge] = field(default_factory=list)
    """Ramp solids (drivable tops with vertical side drop-offs)."""
    path_xy: tuple | None = None
    """Waypoints ((x, y), ...) of a polyline robot path instead of the ellipse."""

    # ground -------------------------------------------------------------------------
    def ground_height(
        self, x: np.ndarray | float, y: np.ndarray | float | None = None
    ) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self.ramp is None:
            return np.zeros_like(x) + self.floor_z
        x0, x1, slope = self.ramp
        return np.clip(x - x0, 0.0, x1 - x0) * slope + self.floor_z

    def support_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height of what a robot stands on at (x, y): the ground, or the top of a ramp,
        platform or stair under it."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        h = self.ground_height(x, y)
        for w in self.wedges:
            h = np.where(w.contains_xy(x, y), np.maximum(h, w.top(x)), h)
        for b in self.boxes:
            if b.label in DRIVABLE:
                inb = (x >= b.lo[0]) & (x <= b.hi[0]) & (y >= b.lo[1]) & (y <= b.hi[1])
                h = np.where(inb, np.maximum(h, b.hi[2]), h)
        return h

    # analytic distances --------------------------------------------------------------
    def solids(self) -> tuple[list[Box], list[Cylinder]]:
        return self.boxes, self.cylinders

    def surface_distance(self, pts: np.ndarray, chunk: int = 200_000) -> np.ndarray:
        """Unsigned distance of each point to the nearest surface (solids or ground; ground
        distance is vertical, an upper bound on a ramp)."""
        pts = np.asarray(pts, dtype=np.float64)
        out = np.empty(len(pts))
        for s in range(0, len(pts), chunk):
            p = pts[s : s + chunk]
            d = np.abs(p[:, 2] - self.ground_height(p[:, 0], p[:, 1]))
            for b in self.boxes:
                d = np.minimum(d, np.abs(box_sdf(p, b)))
            for c in self.cylinders:
                d = np.minimum(d, np.abs(cylinder_sdf(p, c)))
            out[s : s + chunk] = d
        return out

    def obstacles_between(self, z_lo: float, z_hi: float) -> tuple[list[Box], list[Cylinder]]:
        """Primitives with some part between z_lo and z_hi above the local ground."""

        def hits(lo: float, hi: float, g: float) -> bool:
            return hi > g + z_lo and lo < g + z_hi

        boxes = [
            b
            for b in self.boxes
            if hits(b.lo[2], b.hi[2], float(self.ground_height((b.lo[0] + b.hi[0]) / 2)))
        ]
        cyls = [c for c in self.cylinders if hits(c.z_lo, c.z_hi, float(self.ground_height(c.x)))]
        return boxes, cyls

    def footprint_closest(
        self,
        xy: np.ndarray,
        z_lo: float = 0.2,
        z_hi: float = 0.7,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(signed 2-D distance, closest footprint point) from each xy to the footprints of
        the primitives reaching into [z_lo, z_hi] above ground (negative inside)."""
        xy = np.asarray(xy, dtype=np.float64)
        best = np.full(len(xy), np.inf)
        closest = np.full((len(xy), 2), np.nan)
        boxes, cyls = self.obstacles_between(z_lo, z_hi)
        for b in boxes:
            lo, hi = np.asarray(b.lo[:2]), np.asarray(b.hi[:2])
            q = np.abs(xy - (lo + hi) / 2) - (hi - lo) / 2
            sd = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
            cp = np.clip(xy, lo, hi)
            better = sd < best
            best[better], closest[better] = sd[better], cp[better]
        for c in cyls:
            v = xy - (c.x, c.y)
            n = np.linalg.norm(v, axis=1)
            sd = n - c.radius
            cp = np.array([c.x, c.y]) + v / np.maximum(n, 1e-12)[:, None] * c.radius
            better = sd < best
            best[better], closest[better] = sd[better], cp[better]
        return best, closest

    def footprint_distance(
        self,
        xy: np.ndarray,
        z_lo: float = 0.2,
        z_hi: float = 0.7,
    ) -> np.ndarray:
        """Signed 2-D distance to the nearest obstacle footprint (see footprint_closest)."""
        return self.footprint_closest(xy, z_lo, z_hi)[0]

    # robot path ---------------------------------------------------------------------
    def base_poses(self, n_frames: int) -> np.ndarray:
        """(N, 4, 4) world-from-base poses along the loop, yaw along travel, pitch with the
        ground slope."""
        if self.path_xy is not None:
            wp = np.asarray(self.path_xy, dtype=np.float64)
            seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
            cum = np.concatenate([[0.0], np.cumsum(seg)])
            u = np.linspace(0.0, cum[-1], n_frames)
            x, y = np.interp(u, cum, wp[:, 0]), np.interp(u, cum, wp[:, 1])
            k = np.clip(np.searchsorted(cum, u, side="right") - 1, 0, len(seg) - 1)
            d = np.diff(wp, axis=0)[k]
            dx, dy = d[:, 0], d[:, 1]
        else:
            a, b = self.path_radii_m
            s = np.linspace(0.0, 2 * math.pi, n_frames, endpoint=False)
            x, y = a * np.cos(s), b * np.sin(s)
            dx, dy = -a * np.sin(s), b * np.cos(s)
        yaw = np.arctan2(dy, dx)
        eps = 1e-3
        c, sn = np.cos(yaw), np.sin(yaw)
        gx = self.support_height(x + eps * c, y + eps * sn) - self.support_height(
            x - eps * c, y - eps * sn
        )
        pitch = -np.arctan2(gx, 2 * eps)  # nose up on an ascending slope (ROS: +pitch = down)
        T = np.zeros((n_frames, 4, 4))
        ypr = np.stack([yaw, pitch, np.zeros_like(yaw)], 1)
        T[:, :3, :3] = Rotation.from_euler("ZYX", ypr).as_matrix()
        T[:, 0, 3], T[:, 1, 3] = x, y
        T[:, 2, 3] = self.support_height(x, y) + self.base_height_m
        T[:, 3, 3] = 1.0
        return T

    def T_base_cam(self) -> np.ndarray:
        """Optical frame (z fwd, x right, y down) in the base frame (x fwd, y left, z up)."""
        R_base_opt = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        R = Rotation.from_euler("y", math.radians(self.camera_pitch_deg)).as_matrix() @ R_base_opt
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = self.camera_offset_m
        return T

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(data: dict) -> SceneSpec:
        data = dict(data)
        data["boxes"] = [
            Box(tuple(b["lo"]), tuple(b["hi"]), b.get("label", "box"))
            for b in data.get("boxes", [])
        ]
        data["cylinders"] = [Cylinder(**c) for c in data.get("cylinders", [])]
        data["wedges"] = [Wedge(**w) for w in data.get("wedges", [])]
        for k in ("ramp", "path_radii_m", "camera_offset_m"):
            if data.get(k) is not None:
                data[k] = tuple(data[k])
        if data.get("path_xy") is not None:
            data["path_xy"] = tuple(tuple(p) for p in data["path_xy"])
        return SceneSpec(**data)


def box_sdf(p: np.ndarray, b: Box) -> np.ndarray:
    lo, hi = np.asarray(b.lo), np.asarray(b.hi)
    q = np.abs(p - (lo + hi) / 2) - (hi - lo) / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def cylinder_sdf(p: np.ndarray, c: Cylinder) -> np.ndarray:
    dr = np.hypot(p[:, 0] - c.x, p[:, 1] - c.y) - c.radius
    dz = np.abs(p[:, 2] - (c.z_lo + c.z_hi) / 2) - (c.z_hi - c.z_lo) / 2
    outside = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
    return outside + np.minimum(np.maximum(dr, dz), 0.0)


def _ellipse_distance(spec: SceneSpec, x: float, y: float) -> float:
    a, b = spec.path_radii_m
    s = np.linspace(0, 2 * math.pi, 720)
    return float(np.min(np.hypot(a * np.cos(s) - x, b * np.sin(s) - y)))


def make_scene(
    seed: int = 0,
    ramp: bool = False,
    n_boxes: int = 24,
    n_pillars: int = 10,
    clearance_m: float = 1.3,
) -> SceneSpec:
    """A random garage (deterministic for a seed): four walls, boxes of mixed height, pillars,
    a few low boxes (below obstacle height) and overhanging slabs (above robot height), all
    kept ``clearance_m`` off the robot's path."""
    rng = np.random.default_rng(seed)
    spec = SceneSpec(seed=seed, ramp=(1.0, 5.0, math.tan(math.radians(8.0))) if ramp else None)
    E, t = spec.half_extent_m, 0.2
    wall_h = 2.5 + (float(spec.ground_height(E)) if ramp else 0.0)
    spec.boxes += [
        Box((-E - t, -E - t, 0.0), (E + t, -E, wall_h), "wall"),
        Box((-E - t, E, 0.0), (E + t, E + t, wall_h), "wall"),
        Box((-E - t, -E, 0.0), (-E, E, wall_h), "wall"),
        Box((E, -E, 0.0), (E + t, E, wall_h), "wall"),
    ]

    def place(half_size: float) -> tuple[float, float] | None:
        for _ in range(200):
            x, y = rng.uniform(-E + 1.0, E - 1.0, 2)
            if _ellipse_distance(spec, x, y) > clearance_m + half_size:
                return float(x), float(y)
        return None

    for _ in range(n_boxes):
        sx, sy = rng.uniform(0.4, 1.6, 2)
        h = float(rng.choice([0.5, 0.8, 1.2, 2.0]))
        xy = place(math.hypot(sx, sy) / 2)
        if xy is None:
            continue
        g = float(spec.ground_height(xy[0]))
        spec.boxes.append(
            Box(
                (xy[0] - sx / 2, xy[1] - sy / 2, g - 0.2 if ramp else 0.0),
                (xy[0] + sx / 2, xy[1] + sy / 2, g + h),
            )
        )
    for _ in range(n_pillars):
        r = float(rng.uniform(0.15, 0.4))
        xy = place(r)
        if xy is None:
            continue
        g = float(spec.ground_height(xy[0]))
        spec.cylinders.append(Cylinder(xy[0], xy[1], r, g - 0.2 if ramp else 0.0, g + 2.5))
    for _ in range(4):  # low clutter a robot drives over
        xy = place(0.5)
        if xy is not None:
            g = float(spec.ground_height(xy[0]))
            spec.boxes.append(
                Box(
                    (xy[0] - 0.4, xy[1] - 0.4, g - 0.2 if ramp else 0.0),
                    (xy[0] + 0.4, xy[1] + 0.4, g + 0.08),
                    "low",
                )
            )
    # Overhangs over the path: slabs well above the robot (a robot drives under them).
    a, b = spec.path_radii_m
    for ang in (0.6, 2.4, 4.0):
        x, y = a * math.cos(ang), b * math.sin(ang)
        g = float(spec.ground_height(x))
        spec.boxes.append(
            Box((x - 0.6, y - 0.6, g + 1.6), (x + 0.6, y + 0.6, g + 1.75), "overhang")
        )
    return spec


def shifted(spec: SceneSpec, dz: float) -> SceneSpec:
    """The same scene with the floor and everything on it raised by dz (a world frame whose
    z = 0 is not the floor)."""

    return replace(
        spec,
        floor_z=spec.floor_z + dz,
        boxes=[
            Box((b.lo[0], b.lo[1], b.lo[2] + dz), (b.hi[0], b.hi[1], b.hi[2] + dz), b.label)
            for b in spec.boxes
        ],
        cylinders=[replace(c, z_lo=c.z_lo + dz, z_hi=c.z_hi + dz) for c in spec.cylinders],
        wedges=[replace(w, z_lo=w.z_lo + dz) for w in spec.wedges],
    )


def _walls(E: float, h: float, z0: float = 0.0, t: float = 0.2) -> list[Box]:
    return [
        Box((-E - t, -E - t, z0), (E + t, -E, z0 + h), "wall"),
        Box((-E - t, E, z0), (E + t, E + t, z0 + h), "wall"),
        Box((-E - t, -E, z0), (-E, E, z0 + h), "wall"),
        Box((E, -E, z0), (E + t, E, z0 + h), "wall"),
    ]


def ramp_platform_scene() -> SceneSpec:
    """A 2.4 m wide ramp rising at 5.7 degrees (slope 0.1) to 0.8 m, then a 2.4 m x 2 m
    platform at 0.8 m, both with vertical drop-offs at their sides; tall boxes on the floor
    beside them; the robot drives up the ramp onto the platform."""
    spec = SceneSpec(half_extent_m=10.0, seed=0, path_xy=((-9.0, 0.0), (-6.5, 0.0), (3.3, 0.0)))
    spec.boxes += _walls(spec.half_extent_m, 2.5)
    spec.wedges.append(Wedge(-6.0, 2.0, -1.2, 1.2, 0.0, 0.0, 0.8))
    spec.boxes.append(Box((2.0, -1.2, 0.0), (4.0, 1.2, 0.8), "platform"))
    for x in (-4.0, -1.0, 2.0):
        for y in (-2.6, 2.6):
            spec.boxes.append(Box((x - 0.4, y - 0.4, 0.0), (x + 0.4, y + 0.4, 2.0), "box"))
    return spec


def stairs_scene(riser_m: float = 0.17, tread_m: float = 0.3, steps: int = 5) -> SceneSpec:
    """A flight of stairs (risers ``riser_m``) up to a 2 m landing, seen from the floor by a
    robot driving towards it and turning away."""
    spec = SceneSpec(half_extent_m=8.0, seed=0, path_xy=((-6.0, -0.5), (-1.5, -0.5), (-1.5, -4.0)))
    spec.boxes += _walls(spec.half_extent_m, 2.5)
    for k in range(steps):
        x0 = k * tread_m
        spec.boxes.append(Box((x0, -1.0, 0.0), (x0 + tread_m, 1.0, (k + 1) * riser_m), "stair"))
    xl = steps * tread_m
    spec.boxes.append(Box((xl, -1.0, 0.0), (xl + 2.0, 1.0, steps * riser_m), "platform"))
    return spec


def block_scene() -> SceneSpec:
    """Solid obstacles of exact size around an elliptical loop: a 3 m x 3 m block, tall boxes
    0.3-1.5 m wide, pillars, and low (0.15 m) boxes the robot drives over."""
    spec = SceneSpec(half_extent_m=9.0, seed=0, path_radii_m=(5.5, 4.0))
    spec.boxes += _walls(spec.half_extent_m, 2.5)
    spec.boxes.append(Box((-1.5, -1.5, 0.0), (1.5, 1.5, 2.0), "block"))
    for x, y, w in (
        (7.3, 0.0, 1.5),
        (-7.3, 1.0, 1.0),
        (3.0, 6.8, 0.6),
        (-3.0, -6.8, 0.3),
        (0.0, 6.9, 0.8),
        (4.0, -6.7, 1.2),
        (-4.5, 6.7, 0.5),
    ):
        spec.boxes.append(Box((x - w / 2, y - w / 2, 0.0), (x + w / 2, y + w / 2, 1.5), "box"))
    spec.cylinders.append(Cylinder(6.8, 4.5, 0.3, 0.0, 2.5))
    for x, y in ((5.5, 0.0), (-5.5, 0.0)):
        spec.boxes.append(Box((x - 0.4, y - 0.4, 0.0), (x + 0.4, y + 0.4, 0.15), "low"))
    return spec


def build_raycasting_scene(spec: SceneSpec):
    """An Open3D RaycastingScene of the ground mesh and every primitive."""
    from ipmap._o3d import o3d as _load_o3d

    o3d = _load_o3d()

    scene = o3d.t.geometry.RaycastingScene()
    E = spec.half_extent_m + 2.0
    xs = np.arange(-E, E + 0.25, 0.5)
    if spec.ramp is not None:
        xs = np.unique(np.concatenate([xs, spec.ramp[:2]]))
    ys = np.array([-E, E])
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    verts = np.stack([X.ravel(), Y.ravel(), spec.ground_height(X.ravel())], axis=1)
    nx, ny = len(xs), len(ys)
    tris = []
    for i in range(nx - 1):
        a, b, c, d = i * ny, i * ny + 1, (i + 1) * ny, (i + 1) * ny + 1
        tris += [(a, c, b), (b, c, d)]
    ground = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(np.array(tris))
    )
    meshes = [ground]
    for bx in spec.boxes:
        lo, hi = np.asarray(bx.lo), np.asarray(bx.hi)
        m = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
        m.translate(lo)
        meshes.append(m)
    for w in spec.wedges:
        v = np.array(
            [
                [w.x0, w.y0, w.z_lo],
                [w.x1, w.y0, w.z_lo],
                [w.x1, w.y1, w.z_lo],
                [w.x0, w.y1, w.z_lo],
                [w.x0, w.y0, w.z_lo + w.h0],
                [w.x1, w.y0, w.z_lo + w.h1],
                [w.x1, w.y1, w.z_lo + w.h1],
                [w.x0, w.y1, w.z_lo + w.h0],
            ]
        )
        f = np.array(
            [
                [0, 2, 1],
                [0, 3, 2],
                [4, 5, 6],
                [4, 6, 7],
                [0, 1, 5],
                [0, 5, 4],
                [1, 2, 6],
                [1, 6, 5],
                [2, 3, 7],
                [2, 7, 6],
                [3, 0, 4],
                [3, 4, 7],
            ]
        )
        meshes.append(
            o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
        )
    for cyl in spec.cylinders:
        m = o3d.geometry.TriangleMesh.create_cylinder(
            cyl.radius, cyl.z_hi - cyl.z_lo, resolution=96
        )
        m.translate((cyl.x, cyl.y, (cyl.z_lo + cyl.z_hi) / 2))
        meshes.append(m)
    for m in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return scene


def render_depth(
    scene, camera: Camera, T_world_cam: np.ndarray, max_range_m: float = 20.0
) -> np.ndarray:
    """Depth (metres, float32, 0 = no return) seen from ``T_world_cam``."""
    import open3d.core as o3c

    rx, ry = camera.ray_grid()
    dirs_cam = np.stack([rx, ry, np.ones_like(rx)], axis=-1).reshape(-1, 3)
    dirs = dirs_cam @ T_world_cam[:3, :3].T.astype(np.float32)
    rays = np.concatenate(
        [np.broadcast_to(T_world_cam[:3, 3].astype(np.float32), dirs.shape), dirs], axis=1
    )
    # Unnormalised directions with unit z in the camera: t_hit is the depth itself.
    t_hit = scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy()
    depth = t_hit.reshape(camera.height, camera.width).astype(np.float32)
    depth[~np.isfinite(depth) | (depth > max_range_m)] = 0.0
    return depth


def write_demo_scene(
    out_dir: Path | str,
    seed: int = 0,
    n_frames: int = 300,
    ramp: bool = False,
    camera: Camera = DEMO_CAMERA,
    spec: SceneSpec | None = None,
    progress=None,
) -> Path:
    """Render the scene along the path and write an iPlanner CollectedData folder.

    Returns the folder. Writes ``scene.json`` with the primitives (the ground truth).
    """
    import cv2

    out = Path(out_dir)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    spec = spec or make_scene(seed, ramp=ramp)
    scene = build_raycasting_scene(spec)
    T_wb = spec.base_poses(n_frames)
    T_bc = spec.T_base_cam()
    for i in range(n_frames):
        depth = render_depth(scene, camera, T_wb[i] @ T_bc)
        mm = np.round(depth * 1000.0)
        mm[(mm > 65535) | (mm < 0)] = 0
        cv2.imwrite(str(out / "depth" / f"{i}.png"), mm.astype(np.uint16))
        if progress is not None:
            progress.update(1)
    write_pose_files(out, T_wb, T_bc, camera, intrinsic_numbers=12)
    write_text_atomic(
        out / "scene.json",
        json.dumps({"seed": seed, "frames": n_frames, "spec": spec.to_json()}, indent=1),
    )
    return out


def load_scene_spec(folder: Path | str) -> SceneSpec:
    data = json.loads((Path(folder) / "scene.json").read_text())
    return SceneSpec.from_json(data["spec"])
