"""Sources: one module per input kind, each turning a path into a :class:`Sequence`."""

from __future__ import annotations

import math
import os
from pathlib import Path

from ipmap.config import SourceConfig
from ipmap.errors import ConfigError, InputError, setting
from ipmap.frames import Sequence
from ipmap.sources import iplanner, rosbag, sevenscenes, tum
from ipmap.sources.rosbag import is_bag

FOLDER_KINDS = ("iplanner", "tum", "7scenes")
KINDS = (*FOLDER_KINDS, rosbag.KIND)
#: SourceConfig fields only a bag reader uses.
BAG_ONLY = ("depth_topic", "camera_info_topic", "pose_topic", "world_frame", "camera_frame",
            "base_frame", "extrinsic")


def detect(path: Path) -> str:
    """The source kind of ``path`` (raises InputError when nothing matches)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if is_bag(path):
        return rosbag.KIND
    if not path.is_dir():
        raise InputError(f"{path}: not a source folder")
    for kind, module in (("iplanner", iplanner), ("tum", tum), ("7scenes", sevenscenes)):
        if module.looks_like(path):
            return kind
    raise InputError(
        f"{path}: not a known source (expected an iPlanner folder with depth/ and "
        f"odom_ground_truth.txt, a TUM folder with depth.txt and groundtruth.txt, a 7-Scenes "
        f"folder with frame-*.depth.png, or a ROS bag)"
    )


def open_source(path: Path | str | list, cfg: SourceConfig | None = None) -> Sequence:
    """Open any supported source and apply stride / keyframe / max-frame selection."""
    cfg = cfg or SourceConfig()
    paths = [Path(p) for p in path] if isinstance(path, list | tuple) else [Path(path)]
    kind = cfg.source_type or detect(paths[0])
    if kind not in KINDS:
        raise ConfigError(f"unknown source type {kind!r} (choose from {', '.join(KINDS)})")
    cfg.validate()
    if kind != rosbag.KIND:  # silently ignoring them would hide a wrong recording or option
        given = [setting(name) for name in BAG_ONLY if getattr(cfg, name) is not None]
        if cfg.time_source != "header":
            given.append(setting("time_source", cfg.time_source))
        if given:
            raise ConfigError(f"{paths[0]}: {', '.join(given)} only apply to ROS bags, and "
                              f"this is a {kind} source")
    if kind == rosbag.KIND:
        seq = rosbag.open_bag(paths, cfg)
        return _thin(seq, cfg)
    if len(paths) > 1:
        raise ConfigError("give one source folder (several files only for ROS 1 bags)")
    p = paths[0]
    if not p.is_dir():
        raise InputError(f"{p}: not a folder (source type {kind})")
    if kind == "iplanner":
        seq = iplanner.open_folder(p, iplanner_compat=cfg.iplanner_compat,
                                   flat_ground=cfg.flat_ground)
    elif kind == "tum":
        seq = tum.open_folder(p, intrinsics=cfg.intrinsics, sync_tolerance_s=cfg.sync_tolerance_s)
    else:
        seq = sevenscenes.open_folder(p)
    return _thin(seq, cfg)


def input_files(path: Path | str | list, cfg: SourceConfig | None = None) -> list[Path]:
    """Every file a source reads, sorted: bag files, or all (non-hidden) files under a source
    folder, a 7-Scenes intrinsics file in the parent, and an ``extrinsic`` file. What a build
    hashes to know whether its input changed."""
    cfg = cfg or SourceConfig()
    paths = [Path(p) for p in path] if isinstance(path, list | tuple) else [Path(path)]
    files: set[Path] = set()
    for p in paths:
        if not p.exists():
            raise InputError(f"{p}: no such file or folder")
        if p.is_file():
            files.add(p)
            continue
        for root, dirs, names in os.walk(p):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            files.update(Path(root) / n for n in names if not n.startswith("."))
        parent_intr = p.parent / sevenscenes.INTRINSICS
        if not (p / sevenscenes.INTRINSICS).exists() and parent_intr.is_file():
            files.add(parent_intr)
    if isinstance(cfg.extrinsic, str | Path) and Path(cfg.extrinsic).is_file():
        files.add(Path(cfg.extrinsic))
    return sorted(f for f in files if f.is_file())


def _thin(seq: Sequence, cfg: SourceConfig) -> Sequence:
    return seq.thin(
        stride=cfg.stride, max_frames=cfg.max_frames,
        min_translation_m=cfg.min_translation_m,
        min_rotation_rad=math.radians(cfg.min_rotation_deg),
    )


__all__ = ["KINDS", "detect", "input_files", "is_bag", "open_source"]
