"""iPlanner CollectedData / TrainingData environment folders.

``depth/<i>.png`` (uint16 mm), ``odom_ground_truth.txt`` (base pose per image,
``[x, y, z, qx, qy, qz, qw]``), ``depth_intrinsic.txt`` (12 or 16 numbers) and
``camera_extrinsic.txt`` (``[qx, qy, qz, qw, x, y, z]``, optical frame in the base frame).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ipmap.config import SourceConfig
from ipmap.errors import ConfigError, FormatError, InputError
from ipmap.formats.depth_image import DepthFileReader, read_depth_image
from ipmap.formats.iplanner_text import (
    intrinsics_from_numbers,
    parse_number_line,
    read_number_lines,
    read_single_line,
    read_text,
)
from ipmap.frames import Sequence
from ipmap.geometry.camera import Camera
from ipmap.geometry.transforms import (
    euler_xyz_to_matrix,
    matrix_to_euler_xyz,
    pose_matrix,
    quat_is_unit,
)
from ipmap.registry import SOURCE_KINDS, one_folder

KIND = "iplanner"
ODOM = "odom_ground_truth.txt"
INTRINSIC = "depth_intrinsic.txt"
EXTRINSIC = "camera_extrinsic.txt"
#: Not part of iPlanner's layout: ``ipmap extract`` writes each frame's time (s) here.
TIMESTAMPS = "timestamps.txt"
_LEGACY_STAMP = re.compile(r"^\s*np\.float64\((.*)\)\s*$")


def looks_like(path: Path) -> bool:
    return (path / "depth").is_dir() and (path / ODOM).is_file()


def _check_quats(q: np.ndarray, path: Path) -> np.ndarray:
    bad = np.flatnonzero(~quat_is_unit(q))
    if len(bad):
        line = int(bad[0]) + 1
        norm = float(np.linalg.norm(q[bad[0]]))
        raise FormatError(f"{path}:{line}: quaternion is not unit length (norm {norm:.6g})")
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def read_base_poses(path: Path) -> np.ndarray:
    """(N, 4, 4) world-from-base poses of an ``odom_ground_truth.txt``."""
    rows = read_number_lines(path, (7,))
    quats = _check_quats(rows[:, 3:7], path)
    return pose_matrix(rows[:, :3], quats)


def read_extrinsic(path: Path) -> np.ndarray:
    """4x4 base-from-camera pose of a ``camera_extrinsic.txt``."""
    row = read_single_line(path, (7,))
    quat = _check_quats(row[None, :4], path)[0]
    return pose_matrix(row[4:7], quat)


def read_timestamps(path: Path, n: int) -> np.ndarray:
    """(n,) frame times of a ``timestamps.txt`` (one number a line; the ``np.float64(...)``
    lines ipmap 0.x's extract wrote are read too)."""
    values = []
    for no, line in enumerate(read_text(path).splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        m = _LEGACY_STAMP.match(line)
        values.append(parse_number_line(m.group(1) if m else line, path, no, (1,))[0])
    if len(values) != n:
        raise FormatError(f"{path}: {len(values)} timestamps for {n} frames")
    t = np.asarray(values, dtype=np.float64)
    if n > 1 and np.any(np.diff(t) < 0):
        frame = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
        raise FormatError(f"{path}: timestamps go backwards at frame {frame}")
    return t


def iplanner_reference_poses(
    T_world_base: np.ndarray, T_base_cam: np.ndarray, flat_ground: bool
) -> np.ndarray:
    """iPlanner's own approximation: R = R_base R_ext; t = t_base + t_ext (unrotated);
    with ``flat_ground`` the base pitch is zeroed and base z set to the sequence mean."""
    T_wb = T_world_base.copy()
    if flat_ground:
        euler = matrix_to_euler_xyz(T_wb[:, :3, :3])
        euler[:, 1] = 0.0
        T_wb[:, :3, :3] = euler_xyz_to_matrix(euler)
        T_wb[:, 2, 3] = T_wb[:, 2, 3].mean()
    T = np.zeros_like(T_wb)
    T[:, :3, :3] = T_wb[:, :3, :3] @ T_base_cam[:3, :3]
    T[:, :3, 3] = T_wb[:, :3, 3] + T_base_cam[:3, 3]
    T[:, 3, 3] = 1.0
    return T


def open_folder(
    path: Path, *, iplanner_compat: bool = False, flat_ground: bool | None = None
) -> Sequence:
    """Open an iPlanner environment folder.

    By default the camera pose is the exact rigid composition ``T_world_base @ T_base_cam``.
    ``iplanner_compat`` reproduces iPlanner's approximation instead (``flat_ground`` defaults
    to True there, as in its data generation).
    """
    path = Path(path)
    if not (path / "depth").is_dir():
        raise InputError(f"{path / 'depth'}: folder not found (not an iPlanner environment?)")
    T_world_base = read_base_poses(path / ODOM)
    T_base_cam = read_extrinsic(path / EXTRINSIC)
    fx, fy, cx, cy = intrinsics_from_numbers(read_single_line(path / INTRINSIC, (12, 16)))
    n = len(T_world_base)
    missing = [i for i in range(n) if not (path / "depth" / f"{i}.png").is_file()]
    if missing:
        raise InputError(
            f"{path / 'depth'}: {len(missing)} of {n} depth images listed by {ODOM} are "
            f"missing (first: {missing[0]}.png)"
        )
    first = read_depth_image(path / "depth" / "0.png")
    h, w = first.shape
    try:
        camera = Camera(w, h, fx, fy, cx, cy, 0.001 if first.dtype == np.uint16 else 1.0)
    except ConfigError as exc:  # the focal lengths come from the intrinsics file
        raise InputError(f"{path / INTRINSIC}: {exc}") from None
    if (path / TIMESTAMPS).is_file():
        stamps, notes = read_timestamps(path / TIMESTAMPS, n), []
    else:
        stamps = np.arange(n, dtype=np.float64)
        notes = ["no timestamps in an iPlanner folder: timestamp = frame index (s)"]
    if iplanner_compat:
        flat = True if flat_ground is None else flat_ground
        T_world_cam = iplanner_reference_poses(T_world_base, T_base_cam, flat)
        notes.append(f"iPlanner pose approximation (unrotated extrinsic, flat_ground={flat})")
    else:
        T_world_cam = T_world_base @ T_base_cam
    extra = sum(1 for p in (path / "depth").glob("*.png") if p.stem.isdigit()) - n
    if extra > 0:
        notes.append(f"{extra} depth images beyond the {n} poses were ignored")

    read = DepthFileReader(tuple(str(path / "depth" / f"{i}.png") for i in range(n)), (w, h))
    return Sequence(
        kind=KIND,
        path=str(path),
        camera=camera,
        timestamps_s=stamps,
        T_world_cam=T_world_cam,
        read_depth=read,
        source_indices=np.arange(n),
        T_world_base=T_world_base,
        T_base_cam=T_base_cam,
        notes=notes,
    )


class IPlannerFolderSource:
    """Source type ``iplanner``: an iPlanner environment folder read as a recording (not the
    ``iplanner`` cost model, goal mode or export format)."""

    name = KIND
    description = "iPlanner folders with depth/ and odom_ground_truth.txt"
    # iplanner_compat and flat_ground are left out: the other kinds ignore them, as they did
    # before the registry (refusing them there would change what commands accept).
    own_fields: frozenset[str] = frozenset()

    def looks_like(self, path: Path) -> bool:
        return looks_like(path)

    def open(self, paths: list[Path], cfg: SourceConfig) -> Sequence:
        return open_folder(
            one_folder(paths, self.name),
            iplanner_compat=cfg.iplanner_compat,
            flat_ground=cfg.flat_ground,
        )


SOURCE = SOURCE_KINDS.register(IPlannerFolderSource())
