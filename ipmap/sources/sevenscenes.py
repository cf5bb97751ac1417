"""7-Scenes / 3DMatch frame folders: ``frame-NNNNNN.depth.png`` (mm; 0 and 65535 invalid),
``frame-NNNNNN.pose.txt`` (4x4 camera-to-world) and ``camera-intrinsics.txt`` (3x3) in the
folder or its parent. A scene folder holding ``seq-*`` subfolders is read as one recording."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ipmap.config import SourceConfig
from ipmap.errors import FormatError, InputError
from ipmap.formats.depth_image import DepthFileReader, read_depth_image
from ipmap.formats.iplanner_text import intrinsics_from_numbers, read_number_lines
from ipmap.frames import Sequence
from ipmap.geometry.camera import Camera
from ipmap.geometry.transforms import orthonormalize, rotation_error
from ipmap.registry import SOURCE_KINDS, one_folder

KIND = "7scenes"
INTRINSICS = "camera-intrinsics.txt"
_FRAME = re.compile(r"^frame-(\d+)\.depth\.png$")
#: No timestamps in this layout; the sensors ran at 30 Hz.
NOMINAL_RATE_HZ = 30.0


def _frame_files(folder: Path) -> list[tuple[int, Path]]:
    out = []
    for p in folder.iterdir():
        m = _FRAME.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def _seq_folders(path: Path) -> list[Path]:
    if _frame_files(path):
        return [path]
    return sorted(p for p in path.glob("seq-*") if p.is_dir() and _frame_files(p))


def looks_like(path: Path) -> bool:
    return bool(_seq_folders(path))


def read_pose(path: Path) -> np.ndarray:
    rows = read_number_lines(path, (4,))
    if rows.shape != (4, 4):
        raise FormatError(f"{path}: expected a 4x4 matrix, found {rows.shape[0]} rows")
    if not np.allclose(rows[3], (0, 0, 0, 1), atol=1e-6):
        raise FormatError(f"{path}: last row of the pose is not 0 0 0 1")
    if rotation_error(rows, tol=1e-3):
        raise FormatError(f"{path}: rotation block is not orthonormal")
    return orthonormalize(rows)


def open_folder(path: Path) -> Sequence:
    path = Path(path)
    seqs = _seq_folders(path)
    if not seqs:
        raise InputError(f"{path}: no frame-NNNNNN.depth.png files")
    intr = next(
        (
            d / INTRINSICS
            for d in (path, seqs[0], seqs[0].parent, path.parent)
            if (d / INTRINSICS).is_file()
        ),
        None,
    )
    if intr is None:
        raise InputError(f"{path}: {INTRINSICS} not found in the folder or its parent")
    fx, fy, cx, cy = intrinsics_from_numbers(read_number_lines(intr, (3,)).reshape(-1))
    files: list[Path] = []
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    offset = 0.0
    for seq in seqs:
        frames = _frame_files(seq)
        for num, depth_path in frames:
            pose_path = depth_path.with_name(f"frame-{depth_path.name[6:-10]}.pose.txt")
            if not pose_path.is_file():
                raise InputError(f"{pose_path}: pose file not found")
            poses.append(read_pose(pose_path))
            files.append(depth_path)
            stamps.append(offset + num / NOMINAL_RATE_HZ)
        offset = stamps[-1] + 1.0
    first = read_depth_image(files[0])
    h, w = first.shape
    camera = Camera(w, h, fx, fy, cx, cy, 0.001)

    # 7-Scenes marks invalid pixels with 65535.
    read = DepthFileReader(tuple(str(f) for f in files), (w, h), invalid_value=65535)

    notes = [f"intrinsics: {intr}", f"timestamps: frame number / {NOMINAL_RATE_HZ:g} Hz"]
    if len(seqs) > 1:
        notes.append(
            f"{len(seqs)} sequences read as one recording: " + ", ".join(s.name for s in seqs)
        )
    return Sequence(
        kind=KIND,
        path=str(path),
        camera=camera,
        timestamps_s=np.array(stamps),
        T_world_cam=np.stack(poses),
        read_depth=read,
        source_indices=np.arange(len(files)),
        notes=notes,
    )


class SevenScenesSource:
    """Source type ``7scenes``: a 7-Scenes / 3DMatch frame folder (or a scene of ``seq-*``)."""

    name = KIND
    description = "7-Scenes folders with frame-*.depth.png"
    own_fields: frozenset[str] = frozenset()

    def looks_like(self, path: Path) -> bool:
        return path.is_dir() and looks_like(path)

    def open(self, paths: list[Path], cfg: SourceConfig) -> Sequence:
        return open_folder(one_folder(paths, self.name))


SOURCE = SOURCE_KINDS.register(SevenScenesSource())
