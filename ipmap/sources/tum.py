"""TUM RGB-D sequence folders: ``depth.txt``, ``groundtruth.txt``, ``depth/*.png`` (scale 5000)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ipmap.config import SourceConfig
from ipmap.errors import PASS_INTRINSICS, ConfigError, FormatError, InputError, setting
from ipmap.formats.depth_image import DepthFileReader, read_depth_image
from ipmap.formats.iplanner_text import intrinsics_from_numbers, read_number_lines, read_text
from ipmap.frames import Sequence
from ipmap.geometry.camera import Camera
from ipmap.geometry.transforms import interpolate_poses, pose_matrix, quat_is_unit
from ipmap.registry import SOURCE_KINDS, one_folder

KIND = "tum"
#: Published calibrations of the TUM RGB-D Kinects (depth = registered to the colour camera).
FREIBURG_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
ROS_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)
INTRINSIC_FILES = ("intrinsics.txt", "camera-intrinsics.txt", "depth_intrinsic.txt")


def looks_like(path: Path) -> bool:
    return (path / "depth.txt").is_file() and (path / "groundtruth.txt").is_file()


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """``timestamp filename`` lines (``#`` comments skipped)."""
    stamps, names = [], []
    for no, line in enumerate(read_text(path).splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 2:
            raise FormatError(f"{path}:{no}: expected 'timestamp filename', got {s[:60]!r}")
        try:
            t = float(parts[0])
        except ValueError:
            raise FormatError(f"{path}:{no}: {parts[0]!r} is not a timestamp") from None
        if not np.isfinite(t):
            raise FormatError(f"{path}:{no}: non-finite timestamp")
        stamps.append(t)
        names.append(parts[1])
    if not stamps:
        raise FormatError(f"{path}: no entries")
    return np.array(stamps), names


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (M,), world-from-camera poses (M, 4, 4)) sorted by time."""
    rows = read_number_lines(path, (8,))
    bad = np.flatnonzero(~quat_is_unit(rows[:, 4:8]))
    if len(bad):
        raise FormatError(f"{path}: quaternion is not unit length on data row {bad[0] + 1}")
    order = np.argsort(rows[:, 0], kind="stable")
    rows = rows[order]
    keep = np.concatenate([[True], np.diff(rows[:, 0]) > 0])
    rows = rows[keep]
    q = rows[:, 4:8] / np.linalg.norm(rows[:, 4:8], axis=1, keepdims=True)
    return rows[:, 0], pose_matrix(rows[:, 1:4], q)


#: ``freiburg1`` / ``fr1`` (TUM's long and short sequence names) as a word of a folder name.
_FREIBURG = re.compile(r"(?:^|[^a-z0-9])(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)


def freiburg_camera(path: Path) -> str | None:
    """``freiburgN`` when the folder's name (or, for a folder inside one, its parent's) names
    one of TUM's three Kinects, as ``rgbd_dataset_freiburg1_xyz`` or ``fr2_desk`` do."""
    path = path.resolve()
    for name in (path.name, path.parent.name):
        found = {m.group(1) for m in _FREIBURG.finditer(name)}
        if len(found) == 1:
            return f"freiburg{found.pop()}"
    return None


def resolve_intrinsics(path: Path, intrinsics: tuple[float, ...] | None) -> tuple[tuple, str]:
    if intrinsics is not None:
        if len(intrinsics) != 4:
            raise ConfigError(f"{setting('intrinsics')} needs fx,fy,cx,cy")
        return tuple(float(v) for v in intrinsics), "given"
    for name in INTRINSIC_FILES:
        f = path / name
        if f.is_file():
            rows = read_number_lines(f, (3, 4, 9, 12, 16))
            flat = rows.reshape(-1)
            if flat.size == 4:
                return tuple(flat), str(f)
            if flat.size in (9, 12, 16):
                return intrinsics_from_numbers(flat), str(f)
            raise FormatError(f"{f}: expected fx fy cx cy or a 3x3 / 3x4 / 4x4 matrix")
    camera = freiburg_camera(path)
    if camera is not None:
        k = FREIBURG_INTRINSICS[camera]
        return k, (
            f"TUM's published {camera} calibration (fx {k[0]}, fy {k[1]}, cx {k[2]}, "
            f"cy {k[3]}; the folder name says {camera}; --intrinsics overrides it)"
        )
    raise ConfigError(
        f"{path}: no intrinsics: pass {PASS_INTRINSICS} or add intrinsics.txt "
        f"(ROS default for a Kinect would be {','.join(map(str, ROS_DEFAULT_INTRINSICS))})"
    )


def open_folder(
    path: Path, *, intrinsics: tuple[float, ...] | None = None, sync_tolerance_s: float = 0.02
) -> Sequence:
    """Open a TUM RGB-D sequence; each depth frame's pose is interpolated from the ground
    truth (slerp), and frames with no ground-truth sample within the tolerance are dropped."""
    path = Path(path)
    stamps, names = read_file_list(path / "depth.txt")
    gt_t, gt_T = read_groundtruth(path / "groundtruth.txt")
    T, ok = interpolate_poses(gt_t, gt_T, stamps, sync_tolerance_s)
    keep = np.flatnonzero(ok)
    if len(keep) == 0:
        raise InputError(
            f"{path}: no depth frame has ground truth within {sync_tolerance_s * 1e3:g} ms"
        )
    (fx, fy, cx, cy), origin = resolve_intrinsics(path, intrinsics)
    first = read_depth_image(path / names[keep[0]])
    h, w = first.shape
    scale = 1.0 / 5000.0 if first.dtype == np.uint16 else 1.0
    try:
        camera = Camera(w, h, fx, fy, cx, cy, scale)
    except ConfigError as exc:  # name where the intrinsics came from
        raise InputError(f"{path} (intrinsics: {origin}): {exc}") from None

    read = DepthFileReader(tuple(str(path / name) for name in names), (w, h))

    dropped = {}
    if len(keep) < len(stamps):
        dropped[f"no ground truth within {sync_tolerance_s * 1e3:g} ms"] = len(stamps) - len(keep)
    return Sequence(
        kind=KIND,
        path=str(path),
        camera=camera,
        timestamps_s=stamps[keep],
        T_world_cam=T[keep],
        read_depth=read,
        source_indices=keep,
        dropped=dropped,
        notes=[f"intrinsics: {origin}", "depth scale 5000 units/m"],
    )


class TumSource:
    """Source type ``tum``: a TUM RGB-D sequence folder."""

    name = KIND
    description = "TUM folders with depth.txt and groundtruth.txt"
    own_fields: frozenset[str] = frozenset()  # intrinsics, sync_tolerance_s: bags take them too

    def looks_like(self, path: Path) -> bool:
        return looks_like(path)

    def open(self, paths: list[Path], cfg: SourceConfig) -> Sequence:
        return open_folder(
            one_folder(paths, self.name),
            intrinsics=cfg.intrinsics,
            sync_tolerance_s=cfg.sync_tolerance_s,
        )


SOURCE = SOURCE_KINDS.register(TumSource())
