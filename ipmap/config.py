"""Configuration dataclasses shared by the Python API and the CLI (options map 1:1)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ipmap.errors import ConfigError


@dataclass
class SourceConfig:
    """How to read a recording."""

    source_type: str | None = None
    """Force a source kind (``iplanner``, ``tum``, ``7scenes``, ``rosbag``); auto-detect if
    None."""
    intrinsics: tuple[float, float, float, float] | None = None
    """fx, fy, cx, cy in pixels, for sources that carry none (TUM)."""
    iplanner_compat: bool = False
    """Use iPlanner's own pose approximation (unrotated extrinsic translation, flat ground)."""
    flat_ground: bool | None = None
    """With ``iplanner_compat``: zero base pitch and use the mean base z (default True)."""
    sync_tolerance_s: float = 0.02
    """Largest time gap between an image and its nearest pose (or transform) sample."""
    depth_topic: str | None = None
    """Bags: the depth image topic (auto-detected when only one is plausible)."""
    camera_info_topic: str | None = None
    """Bags: the CameraInfo topic giving the intrinsics."""
    pose_topic: str | None = None
    """Bags: an Odometry / PoseStamped / PoseWithCovarianceStamped topic, or ``tf``."""
    world_frame: str | None = None
    """Bags: the frame poses are expressed in (default: the pose topic's frame or the root of
    the TF tree)."""
    camera_frame: str | None = None
    """Bags: the depth camera's optical frame (default: the images' frame_id)."""
    base_frame: str | None = None
    """Bags: the robot base frame: what a PoseStamped topic or ``extrinsic`` refers to, and the
    base pose exported to iPlanner folders (default: the Odometry child or ``base_link``)."""
    extrinsic: tuple[float, ...] | str | None = None
    """Bags: camera optical frame in the base frame, ``x,y,z,qx,qy,qz,qw`` or a file (an
    iPlanner ``camera_extrinsic.txt`` line or a 4x4 matrix); replaces the recorded one."""
    time_source: str = "header"
    """Bags: match images and poses by ``header`` stamps or by bag ``log`` times."""
    stride: int = 1
    """Use every N-th frame."""
    max_frames: int | None = None
    """Use at most this many frames (after stride)."""
    min_translation_m: float = 0.0
    """Keyframes: skip frames until the camera moved this far (0 = off)."""
    min_rotation_deg: float = 0.0
    """Keyframes: or turned this much (0 = off)."""


@dataclass
class FusionConfig:
    """How frames become a world point cloud."""

    voxel_size_m: float = 0.05
    """Edge of the accumulation voxel; the cloud has one point (centroid) per voxel."""
    min_depth_m: float = 0.2
    """Depth below this is discarded."""
    max_depth_m: float = 10.0
    """Depth beyond this is discarded."""
    min_points_per_voxel: int = 1
    """Voxels hit by fewer points are dropped (a cheap noise filter)."""
    outlier_nb_neighbors: int = 0
    """Statistical outlier removal: neighbours considered (0 = off)."""
    outlier_std_ratio: float = 2.0
    """Statistical outlier removal: distance threshold in standard deviations."""
    tsdf: bool = False
    """Integrate a TSDF (Open3D VoxelBlockGrid) and extract its surface instead."""
    tsdf_trunc_voxels: float = 4.0
    """TSDF truncation distance in voxels."""

    def validate(self) -> None:
        if not self.voxel_size_m > 0:
            raise ConfigError(f"voxel size must be positive, got {self.voxel_size_m}")
        if not 0 <= self.min_depth_m < self.max_depth_m:
            raise ConfigError(
                f"need 0 <= min depth < max depth, got {self.min_depth_m}, {self.max_depth_m}"
            )


@dataclass
class ExportConfig:
    """How a recording and its cost map become one environment of a training set."""

    env_name: str | None = None
    """Environment name in the dataset (default: the source's folder or file name)."""
    shard_frames: int = 1024
    """At most this many frames per shard file."""
    compression: str = "zstd"
    """Depth chunk compression: ``zstd`` (small and fast to read), ``lz4`` (fastest),
    ``lzf``, ``gzip`` (readable by plain h5py, slower), ``none``."""
    goals: str = "iplanner"
    """``iplanner``: future trajectory poses (look-aheads); ``costmap``: sampled on the map."""
    lookahead_frames: tuple[int, ...] = (1, 6, 11, 16, 21)
    """``iplanner`` goals: frame offsets of the goal poses (iPlanner's range(1, 26, 5))."""
    goal_distance_m: tuple[float, float] = (1.0, 10.0)
    """``costmap`` goals: range of start-to-goal distances."""
    goals_per_frame: int = 5
    """``costmap`` goals: goals sampled per start frame."""
    goal_max_bearing_deg: float = 45.0
    """``costmap`` goals: largest angle between the robot's heading and the goal (45 keeps
    goals inside a typical depth camera's field of view: a planner avoids what it sees)."""
    val_fraction: float = 0.1
    """Share of segments (or frames) in the validation split."""
    split_by: str = "segment"
    """``segment``: contiguous blocks of frames; ``frame``: single frames (iPlanner; leaks)."""
    segment_frames: int = 50
    """Frames per split segment."""
    guard_frames: int = 10
    """Training samples starting this close to a validation frame are left out."""
    seed: int = 0
    """Seed of the split and of costmap goals."""
    image_size: tuple[int, int] | None = None
    """Store depth resized to (height, width) (nearest neighbour, intrinsics scaled)."""
    format: str = "hdf5"
    """``hdf5`` shards, or ``iplanner`` TrainingData folders with a training list."""
    overwrite: bool = False
    """Replace an environment of the same name (only that one)."""

    def validate(self) -> None:
        checks = [
            (self.shard_frames >= 1, f"shard frames must be >= 1, got {self.shard_frames}"),
            (self.compression in ("zstd", "lz4", "lzf", "gzip", "none"),
             f"compression must be zstd, lz4, lzf, gzip or none, got {self.compression!r}"),
            (self.goals in ("iplanner", "costmap"),
             f"goals must be iplanner or costmap, got {self.goals!r}"),
            (0.0 <= self.val_fraction < 1.0,
             f"val fraction must be in [0, 1), got {self.val_fraction}"),
            (self.split_by in ("segment", "frame"),
             f"split must be by segment or frame, got {self.split_by!r}"),
            (self.segment_frames >= 1, "segment frames must be >= 1"),
            (self.guard_frames >= 0, "guard frames must be >= 0"),
            (all(a >= 1 for a in self.lookahead_frames) and len(self.lookahead_frames) > 0,
             "look-aheads must be positive frame counts"),
            (0 < self.goal_distance_m[0] <= self.goal_distance_m[1],
             f"goal distances must be 0 < min <= max, got {self.goal_distance_m}"),
            (self.goals_per_frame >= 1, "goals per frame must be >= 1"),
            (0 < self.goal_max_bearing_deg <= 180,
             f"goal max bearing must be in (0, 180] degrees, got {self.goal_max_bearing_deg}"),
            (self.format in ("hdf5", "iplanner"), f"format must be hdf5 or iplanner, got "
                                                  f"{self.format!r}"),
            (self.image_size is None or (len(self.image_size) == 2
                                         and min(self.image_size) > 0),
             f"image size must be HEIGHTxWIDTH, got {self.image_size}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(msg)


def to_dict(cfg: Any) -> dict:
    """A dataclass config as a JSON-friendly dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def load_config_file(path: Path) -> dict:
    """Read a YAML or JSON config file into a dict (never executes anything)."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc})") from None
    try:
        if Path(path).suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # yaml and json raise many types; all mean "does not parse"
        msg = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        raise ConfigError(f"{path}: config does not parse: {msg}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: config must be a mapping of option names to values")
    return data


_SCALARS = {"float": (int, float), "int": (int,), "bool": (bool,), "str": (str,),
            "None": (type(None),), "tuple": (tuple, list), "dict": (dict,)}


def _accepts(annotation: str, value: Any) -> bool:
    """Does ``value`` fit a field annotated ``annotation`` (e.g. ``float | None``)?"""
    for part in annotation.split("|"):
        head = part.strip().split("[")[0]
        kinds = _SCALARS.get(head)
        if kinds is None:
            return True  # a nested config or anything else: its own validate() decides
        if isinstance(value, bool) and head != "bool":
            continue
        if isinstance(value, kinds):
            return True
    return False


def apply_overrides(cfg: Any, values: dict, origin: str) -> Any:
    """Return a copy of dataclass ``cfg`` with ``values`` set; unknown keys and values of the
    wrong type are an error naming ``origin``."""
    if not isinstance(values, dict):
        raise ConfigError(f"{origin}: expected a mapping of option names to values, got "
                          f"{type(values).__name__}")
    names = {f.name: f for f in dataclasses.fields(cfg)}
    changes = {}
    for key, value in values.items():
        name = str(key).replace("-", "_")
        if name not in names:
            raise ConfigError(f"{origin}: unknown option {key!r} (known: "
                              f"{', '.join(sorted(names))})")
        annotation = names[name].type if isinstance(names[name].type, str) else ""
        if annotation and not _accepts(annotation, value):
            raise ConfigError(f"{origin}: option {key!r} must be {annotation}, got {value!r}")
        if isinstance(value, list):
            value = tuple(value)
        elif annotation.startswith("float") and isinstance(value, int):
            value = float(value)
        changes[name] = value
    return dataclasses.replace(cfg, **changes)


__all__ = ["ExportConfig", "FusionConfig", "SourceConfig", "apply_overrides",
           "load_config_file", "to_dict"]
