"""Every configuration dataclass, shared by the Python API, config files and the CLI.

Each setting is declared once, here: its type (``Literal`` for a choice), its default, its
meaning (the string after the field) and its range (:data:`RANGES`). The command-line options
are generated from these fields (``cli/options.py``), and every config's ``validate()`` checks
the choices and ranges before any work starts."""

from __future__ import annotations

import ast
import dataclasses
import functools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ipmap.errors import ConfigError, setting
from ipmap.registry import COST_MODELS, EXPORT_FORMATS, SOURCE_KINDS

#: A config file larger than this is not a config (and could take minutes to parse).
MAX_CONFIG_BYTES = 1024**2
#: Values a config may hold once YAML aliases are expanded; a "billion laughs" file holds
#: 10^9 and would hang every later repr() or json.dumps() of it.
MAX_CONFIG_NODES = 100_000


class ConfigBase:
    """What every config class shares: ``validate()`` checks the choices (``Literal`` fields)
    and the ranges of :data:`RANGES`, then the rules that tie several fields together."""

    #: The name messages start with when no ``origin`` is given.
    _origin = "config"

    def validate(self, origin: str | None = None) -> None:
        """Raise a ConfigError naming ``origin`` and the field for the first bad setting."""
        origin = origin or self._origin
        check_ranges(self, origin)
        self._check_across(origin)

    def _check_across(self, origin: str) -> None:
        for wrong in self._cross_checks():
            raise ConfigError(f"{origin}: {wrong}")
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, ConfigBase):
                value._check_across(f"{origin}: {f.name}")

    def _cross_checks(self) -> list[str]:
        """Problems among several fields (each field is in its range already), naming them
        with :func:`~ipmap.errors.setting` (the CLI shows its options there)."""
        return []


@dataclass
class SourceConfig(ConfigBase):
    """How to read a recording."""

    _origin = "source"

    source_type: str | None = None
    """Force a source kind (a registered source type: see docs/sources.md); auto-detect if
    None."""
    intrinsics: tuple[float, float, float, float] | None = None
    """fx, fy, cx, cy in pixels, for sources that carry none (TUM); replaces a bag's
    CameraInfo."""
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
    time_source: Literal["header", "log"] = "header"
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
class FusionConfig(ConfigBase):
    """How frames become a world point cloud."""

    _origin = "fusion"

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

    def _cross_checks(self) -> list[str]:
        if not self.min_depth_m < self.max_depth_m:
            return [
                f"need {setting('min_depth_m')} < {setting('max_depth_m')}, got "
                f"{self.min_depth_m}, {self.max_depth_m}"
            ]
        return []


# The map configs live here, beside the others, so that the command line can show their
# defaults without importing numpy or scipy.
@dataclass
class TerrainConfig(ConfigBase):
    """Obstacle / ground classification."""

    _origin = "terrain"

    mode: Literal["relative", "absolute"] = "relative"
    """``relative`` (elevation map, default) or ``absolute`` (iPlanner's rule)."""
    obstacle_height_m: float = 0.2
    """relative: points higher than this above local ground are obstacles (up to the robot
    height)."""
    robot_height_m: float = 0.7
    """Points higher than this above the ground (ceilings, overhangs) are not obstacles."""
    ground_quantile: float = 0.1
    """relative: the low quantile of z in a cell taken as its support elevation."""
    max_step_m: float = 0.2
    """relative: largest height difference the robot drives over (between neighbouring
    cells and within its footprint); larger risers and drop-offs are obstacle edges."""
    max_slope_rad: float = 0.35
    """relative: steepest support plane (over the footprint) that is traversable."""
    footprint_radius_m: float = 0.3
    """relative: half-width of the square footprint of the slope and step filters."""
    gap_bridge_m: float = 0.15
    """relative: unobserved gaps up to this wide do not split the support surface."""
    dropoff_search_m: float = 2.0
    """relative: a drop-off is found across up to this much unobserved ground below its lip
    (which the lip hides from a sensor above it)."""
    ground_band_m: float = 0.25
    """absolute: |z| below this is ground, obstacles start above it."""
    base_height_m: float | None = None
    """absolute: mean base height h (from odometry when None and known, else robot height)."""


@dataclass
class CostConfig(ConfigBase):
    """Cost layer parameters."""

    _origin = "cost"

    model: str = "esdf"
    """A registered cost model: ``esdf`` (default, smooth function of the signed distance) or
    ``iplanner`` (iPlanner's recipe) built in."""
    resolution_m: float = 0.05
    """Cell size of the 2-D grid."""
    robot_radius_m: float = 0.3
    """Robot radius r: cost rises steeply for d < r."""
    clear_distance_m: float = 1.0
    """Grid extent = data bounds grown by this."""
    inflation_m: float = 0.5
    """esdf: cost decays from 1 at d = r to 0 at d = r + inflation."""
    obstacle_cost: float = 10.0
    """esdf: cost at an obstacle edge (d = 0); it keeps rising inside obstacles."""
    unknown_cost: float = 5.0
    """esdf: cost of unobserved cells."""
    unknown_blur_m: float = 0.1
    """esdf: the unknown mask is blurred by this sigma so the cost has no steps."""
    iplanner_sigma_cells: float = 2.5
    """iplanner: Gaussian sigma of the free-space and final blurs (cells)."""
    iplanner_outlier_neighbors: int = 50
    """iplanner: statistical outlier removal on the obstacle points."""
    iplanner_outlier_std: float = 2.0
    """iplanner: the outlier removal's distance threshold, in standard deviations."""
    min_obstacle_points: int = 1
    """esdf: points an obstacle cell needs (raise on noisy data)."""
    untraversable_cost: float = 1.0
    """esdf, relative terrain: least cost of ground whose slope or step (over the robot's
    footprint) is beyond the terrain limits; 1 is the cost at the robot radius, where the
    robot touches an obstacle."""


@dataclass
class MapConfig(ConfigBase):
    """Everything that shapes a cost map."""

    _origin = "map config"

    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    esdf_3d: bool = False
    """Also compute the 3-D signed distance over the fused voxel grid."""
    esdf_3d_voxel_m: float | None = None
    """3-D ESDF voxel size (default: the 2-D resolution)."""
    esdf_3d_margin_m: float = 0.5
    """3-D ESDF volume = cloud bounds grown by this."""
    frame: str = "world"
    """Name of the frame the map is expressed in (recorded in map.h5)."""


@dataclass
class ExportConfig(ConfigBase):
    """How a recording and its cost map become one environment of a training set."""

    _origin = "export"

    env_name: str | None = None
    """Environment name in the dataset (default: the source's folder or file name)."""
    shard_frames: int = 1024
    """At most this many frames per shard file."""
    compression: Literal["zstd", "lz4", "lzf", "gzip", "none"] = "zstd"
    """Depth chunk compression: ``zstd`` (small and fast to read), ``lz4`` (fastest),
    ``lzf``, ``gzip`` (readable by plain h5py, slower), ``none``."""
    goals: Literal["iplanner", "costmap"] = "iplanner"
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
    split_by: Literal["segment", "frame"] = "segment"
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
    """A registered export format: ``hdf5`` shards, or ``iplanner`` TrainingData folders
    with a training list, built in."""
    overwrite: bool = False
    """Replace an environment of the same name (only that one)."""

    def _cross_checks(self) -> list[str]:
        lo, hi = self.goal_distance_m
        if not lo <= hi:
            return [
                f"{setting('goal_distance_m')} must be (min, max) with min <= max, got "
                f"{short_repr(self.goal_distance_m)}"
            ]
        return []


@dataclass
class TrainConfig(ConfigBase):
    """How ``ipmap train`` trains a planner (what a run directory's config.json records)."""

    _origin = "train"

    epochs: int = 10
    """Passes over the training split."""
    batch_size: int = 16
    """Samples per optimisation step."""
    lr: float = 1e-4
    """AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    lr_schedule: Literal["constant", "cosine"] = "constant"
    """``constant``, or ``cosine``: decay to ``lr_min_ratio`` x lr over the run (its length
    given by epochs, ``max_steps`` or ``max_seconds``, whichever ends it first)."""
    lr_min_ratio: float = 0.05
    """cosine: the final learning rate as a fraction of ``lr``."""
    warmup_steps: int = 0
    """Linear learning-rate warm-up from 0 over this many steps."""
    hard_weight: float = 1.0
    """Draw samples whose straight line to the goal passes through cost (near or into an
    obstacle) this many times as often as the others (1 = uniform): the rest mostly teach
    "go straight", which the straight-line prior already knows."""
    goal_channel: bool = False
    """Give the network a second input channel: per pixel, the horizontal angle (radians)
    between that pixel's ray and the goal's direction in the planning frame, so it need not
    learn from data which image columns lie towards the goal (not in iPlanner's network)."""
    mirror: bool = False
    """Augment: for a random half of each batch, mirror the depth image left-right and the
    goal's y, and mirror the predicted path back before it is scored (a planner that is
    right on the mirrored world is right on this one)."""
    input: Literal["depth", "bev"] = "depth"
    """Network input: ``depth``, the depth image as in iPlanner; or ``bev``, the same depth
    points as a bird's-eye grid in the planning frame (counts per cell and height band, plus
    the straight line to the goal) read by a small CNN (see :mod:`ipmap.train.bev`)."""
    bev_cell_m: float = 0.2
    """bev: grid cell size."""
    bev_forward_m: float = 9.6
    """bev: the grid covers this far ahead of the start."""
    bev_lateral_m: float = 9.6
    """bev: the grid's width, centred on the start."""
    image_size: tuple[int, int] = (360, 640)
    """Network input (height, width); depth is resized with nearest neighbour."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """``auto`` (CUDA when available), ``cpu`` or ``cuda``."""
    workers: int = 2
    """DataLoader worker processes (0 = load in the training process)."""
    max_steps: int | None = None
    """Stop after this many optimisation steps in total."""
    max_seconds: float | None = None
    """Stop after this much training time (a fixed compute budget)."""
    seed: int = 0
    """Seed of the weights' initialisation, the sample order and augmentation."""
    resume: bool = False
    """Continue from RUN_DIR/last.pt."""
    keypoints: int = 5
    """Key points of the predicted path (n)."""
    points_per_segment: int = 10
    """Spline points between neighbouring key points (m)."""
    encoder_width: int = 64
    """Channels of the first ResNet-18 stage (64 as in ResNet-18; smaller trains faster)."""
    straight_prior: bool = True
    """Predict key points as offsets from the straight line to the goal."""
    alpha: float = 0.5
    """Weight of the obstacle cost (paper's code: 0.5)."""
    delta: float = 5.0
    """Weight of the goal cost log(d + 1) (paper's code: 5)."""
    gamma: float = 2.0
    """Weight of the motion cost (paper's code: 2)."""
    epsilon: float = 1.0
    """Weight of the fear (collision probability) loss."""
    collision_cost: float | None = None
    """Cost above which a path point counts as a collision (default: 1.0 for esdf maps, where
    cost 1 is the robot radius; 0.5 for iplanner maps, iPlanner's own threshold)."""
    descent_slope: float = 0.0
    """Per metre: inside the collision region (cost at or above ``collision_cost``,
    unobserved space included) train on ``collision_cost + descent_slope x`` the depth into
    it instead of the map's cost, which is flat on unobserved cells such as the inside of a
    box and so gives a path through it no gradient out (0 = the map's cost as it is)."""
    fear_horizon_m: float = 2.0
    """The fear label looks at this much of the path's length."""
    max_depth_m: float = 10.0
    """Depth beyond this is treated as no return (0), and input depth is divided by it."""
    sampling: Literal["bilinear", "bicubic"] = "bilinear"
    """Cost map interpolation at path points: ``bilinear`` or ``bicubic``."""
    preview_samples: int = 4
    """Validation samples drawn in each epoch's preview image."""

    def bev_grid(self):
        """The :class:`~ipmap.train.bev.BevGrid` of ``input = bev`` (None otherwise)."""
        if self.input != "bev":
            return None
        from ipmap.train.bev import BevGrid

        return BevGrid(self.bev_cell_m, self.bev_forward_m, self.bev_lateral_m)

    def _cross_checks(self) -> list[str]:
        problems = []
        if self.input == "bev" and self.goal_channel:
            problems.append(
                f"the goal channel ({setting('goal_channel')}) is for depth input "
                f"(bev input draws the goal line itself)"
            )
        if min(self.bev_forward_m, self.bev_lateral_m) < 8 * self.bev_cell_m:
            problems.append(
                f"the bev grid needs at least 8 cells each way: "
                f"{setting('bev_forward_m')} and {setting('bev_lateral_m')} >= 8 x "
                f"{setting('bev_cell_m')} ({8 * self.bev_cell_m:g})"
            )
        if max(self.bev_forward_m, self.bev_lateral_m) > 1024 * self.bev_cell_m:
            problems.append(
                f"the bev grid may have at most 1024 cells each way: "
                f"{setting('bev_forward_m')} and {setting('bev_lateral_m')} <= 1024 x "
                f"{setting('bev_cell_m')} ({1024 * self.bev_cell_m:g})"
            )
        return problems


@dataclass
class WorldConfig(ConfigBase):
    """How a world for closed-loop evaluation is read: its free-space grid and obstacles."""

    _origin = "world"

    resolution_m: float = 0.05
    """Cell size of the free-space grid."""
    obstacle_height_m: float = 0.2
    """Geometry higher than this above the floor is an obstacle ..."""
    robot_height_m: float = 0.7
    """... up to this height (overhangs above it are driven under)."""
    floor_z_m: float | None = None
    """Floor height (meshes and box lists; estimated when None)."""
    margin_m: float = 0.5
    """The grid extends this far beyond the floor (to see a robot leave it)."""

    def _cross_checks(self) -> list[str]:
        if not self.obstacle_height_m < self.robot_height_m:
            return [
                f"{setting('obstacle_height_m')} must be below {setting('robot_height_m')}, "
                f"got {self.obstacle_height_m} and {self.robot_height_m}"
            ]
        return []


@dataclass
class EvalConfig(ConfigBase):
    """How ``ipmap evaluate`` runs its closed-loop episodes."""

    _origin = "evaluate"

    episodes: int = 20
    """Episodes (start and goal pairs) per planner."""
    seed: int = 0
    """Seed of the episodes' starts and goals, and of the depth noise."""
    replan_distance_m: float = 0.5
    """The base moves this far along each predicted path before planning again."""
    goal_tolerance_m: float = 0.5
    """Success within this distance of the goal."""
    max_steps: int = 100
    """Planning steps before an episode times out."""
    distance_m: tuple[float, float] = (3.0, 15.0)
    """Straight-line distance between start and goal."""
    require_obstacle: bool = False
    """Only episodes whose straight line to the goal hits an obstacle."""
    robot_radius_m: float | None = None
    """Collision radius (default: the run's training maps', else 0.3)."""
    obstacle_height_m: float | None = None
    """Obstacles start this high above the floor (default: the training maps', else 0.2)."""
    robot_height_m: float | None = None
    """Obstacles end this high above the floor (default: the training maps', else 0.7)."""
    resolution_m: float = 0.05
    """Cell size of the world's free-space grid."""
    floor_z_m: float | None = None
    """Floor height of a mesh or box world (default: estimated from the geometry)."""
    plan_margin_m: float = 0.05
    """The oracle's shortest paths keep this much clearance beyond the robot radius."""
    goal_horizon_m: float = 8.0
    """The goal is given to the network at most this far away, along its direction (the
    benchmark trains on goals up to 8 m); 0 = the true goal."""
    depth_noise: float = 0.0
    """Gaussian depth noise, standard deviation as a fraction of the depth."""
    dropout: float = 0.0
    """Fraction of depth pixels dropped (no return)."""
    base_height_m: float | None = None
    """Base frame height above the floor (default: from the run's dataset)."""
    checkpoint: Literal["best", "last"] = "best"
    """The run's checkpoint to evaluate."""
    figures: int = 3
    """Episodes drawn in detail (depth, predicted path, map)."""

    def _cross_checks(self) -> list[str]:
        lo, hi = self.distance_m
        if not lo <= hi:
            return [
                f"{setting('distance_m')} must be (min, max) with min <= max, got "
                f"{short_repr(self.distance_m)}"
            ]
        return []


def to_dict(cfg: Any) -> dict:
    """A dataclass config as a JSON-friendly dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def _yaml_loader():
    """yaml.SafeLoader that refuses duplicate keys and reads ``1e6`` as a float (YAML 1.1
    wants ``1.0e+6``; a user writing 1e6 means the number)."""
    import yaml

    class Loader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    dup = key in seen
                    seen.add(key)
                except TypeError:  # an unhashable key: the base class explains it
                    continue
                if dup:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {short_repr(key)}", key_node.start_mark
                    )
            return super().construct_mapping(node, deep)

    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
        list("-+0123456789"),
    )
    return Loader


def expanded_size(data: Any, limit: int = MAX_CONFIG_NODES) -> int:
    """How many values ``data`` holds with shared (aliased) parts counted every time they are
    used, stopping at ``limit``; each distinct object is visited once."""
    memo: dict[int, int] = {}

    def size(obj: Any) -> int:
        key = id(obj)
        if key in memo:
            return memo[key]
        n = 1
        if isinstance(obj, dict):
            items = [*obj.keys(), *obj.values()]
        elif isinstance(obj, list | tuple):
            items = list(obj)
        else:
            items = []
        for item in items:
            n += size(item)
            if n > limit:
                break
        memo[key] = n = min(n, limit + 1)
        return n

    return size(data)


def load_config_file(path: Path) -> dict:
    """Read a YAML or JSON config file into a dict (never executes anything; bounded in size,
    also after YAML aliases are expanded; duplicate keys refused)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
        text = raw.decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: config is not UTF-8 text") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: over {MAX_CONFIG_BYTES // 1024} KB, too large for a config")
    try:
        if Path(path).suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.load(text, Loader=_yaml_loader())  # noqa: S506 (a SafeLoader)
        too_big = expanded_size(data) > MAX_CONFIG_NODES
    except RecursionError:
        raise ConfigError(f"{path}: config does not parse: nested too deeply") from None
    except Exception as exc:  # yaml and json raise many types; all mean "does not parse"
        lines = [ln for ln in str(exc).splitlines() if ln.strip()]
        msg = " ".join(ln.strip() for ln in lines[:4])[:200] if lines else type(exc).__name__
        raise ConfigError(f"{path}: config does not parse: {msg}") from None
    if too_big:
        raise ConfigError(
            f"{path}: config holds over {MAX_CONFIG_NODES} values once its YAML "
            f"aliases are expanded; refusing it"
        )
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: config must be a mapping of option names to values")
    return data


def short_repr(value: Any, limit: int = 80) -> str:
    from ipmap.dataset.schema import short_repr as bounded

    return bounded(value, limit)


_SCALARS = {
    "float": (int, float),
    "int": (int,),
    "bool": (bool,),
    "str": (str,),
    "None": (type(None),),
    "tuple": (tuple, list),
    "dict": (dict,),
}


def _accepts_one(head: str, value: Any) -> bool:
    kinds = _SCALARS.get(head)
    if kinds is None:
        return True
    if isinstance(value, bool) and head != "bool":
        return False
    return isinstance(value, kinds)


def _accepts(annotation: str, value: Any) -> bool:
    """Does ``value`` fit a field annotated ``annotation`` (e.g. ``float | None``,
    ``tuple[int, int]``, ``tuple[float, ...]``)?"""
    for part in re.split(r"\|(?![^\[]*\])", annotation):
        part = part.strip()
        head = part.split("[")[0]
        if head not in _SCALARS:
            return True  # a nested config or anything else: its own validate() decides
        if not _accepts_one(head, value):
            continue
        if head == "tuple" and "[" in part:
            inner = [t.strip() for t in part[part.index("[") + 1 : part.rindex("]")].split(",")]
            if inner[-1] == "...":
                if not all(_accepts_one(inner[0], v) for v in value):
                    continue
            elif len(value) != len(inner) or not all(
                _accepts_one(t, v) for t, v in zip(inner, value, strict=True)
            ):
                continue
        return True
    return False


def apply_overrides(cfg: Any, values: dict, origin: str) -> Any:
    """Return a copy of dataclass ``cfg`` with ``values`` set; unknown keys and values of the
    wrong type are an error naming ``origin``."""
    if not isinstance(values, dict):
        raise ConfigError(
            f"{origin}: expected a mapping of option names to values, got {type(values).__name__}"
        )
    names = {f.name: f for f in dataclasses.fields(cfg)}
    changes = {}
    for key, value in values.items():
        name = str(key).replace("-", "_")
        if name not in names:
            raise ConfigError(
                f"{origin}: unknown option {key!r} (known: {', '.join(sorted(names))})"
            )
        declared = names[name].type
        annotation = declared if isinstance(declared, str) else ""
        if annotation and not _accepts(annotation, value):
            raise ConfigError(
                f"{origin}: option {short_repr(key)} must be {annotation}, got {short_repr(value)}"
            )
        if isinstance(value, list | tuple):
            value = tuple(
                float(v) if annotation.startswith("tuple[float") and isinstance(v, int) else v
                for v in value
            )
        elif annotation.startswith("float") and isinstance(value, int):
            value = float(value)
        changes[name] = value
    out = dataclasses.replace(cfg, **changes)
    check_ranges(out, origin)
    return out


# -- ranges ---------------------------------------------------------------------------------
def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


POSITIVE = (lambda v: _num(v) and v > 0, "a positive number")
NON_NEGATIVE = (lambda v: _num(v) and v >= 0, "a number >= 0")
FINITE = (_num, "a finite number")
#: Counts, sizes and seeds stay below 2^31: larger ones overflow numpy's and torch's integers
#: deep inside the work instead of failing here.
MAX_COUNT = 2**31 - 1
COUNT = (lambda v: _int(v) and 0 <= v <= MAX_COUNT, "an integer >= 0 (below 2^31)")
AT_LEAST_1 = (lambda v: _int(v) and 1 <= v <= MAX_COUNT, "an integer >= 1 (below 2^31)")
#: Heights above the ground: beyond a kilometre they are not a robot's (and overflow the
#: terrain kernels' integer cell heights).
HEIGHT = (lambda v: _num(v) and 0 < v <= 1000, "a positive number of metres, at most 1000")
FRACTION = (lambda v: _num(v) and 0 <= v <= 1, "a number in [0, 1]")


def optional(rule: tuple) -> tuple:
    return (lambda v: v is None or rule[0](v), f"{rule[1]} or null")


class _Registered:
    """The text of a :func:`registered` rule, read when an error is raised (so that it lists
    entries registered after this module was imported)."""

    def __init__(self, registry: Any, nullable: bool) -> None:
        self.registry, self.nullable = registry, nullable

    def __str__(self) -> str:
        return f"one of {', '.join(self.registry.names())}" + (" or null" if self.nullable else "")


def registered(registry: Any, nullable: bool = False) -> tuple:
    """A name (or alias) of an entry of ``registry`` (:mod:`ipmap.registry`); ``nullable``:
    or None."""
    return (lambda v: (nullable and v is None) or v in registry, _Registered(registry, nullable))


def numbers(n: int | None, rule: tuple = FINITE) -> tuple:
    """A tuple of ``n`` (None: one or more) values each following ``rule``."""
    size = f"{n}" if n else "one or more"
    return (
        lambda v: (
            isinstance(v, tuple | list)
            and (len(v) == n if n else len(v) > 0)
            and all(rule[0](x) for x in v)
        ),
        f"{size} values, each {rule[1]}",
    )


#: Range of every numeric setting, by config class name: one table keeps the rules, and
#: their messages, in one place (the choices of ``Literal`` fields come from the fields'
#: types, see :func:`choices`). ``validate()``, config files and the CLI all check against it.
#: Map cell sizes ipmap makes and reads (``CostMap.load`` checks stored maps against them):
#: finer than 0.1 mm or coarser than 100 m is no robot's map.
MIN_RESOLUTION_M, MAX_RESOLUTION_M = 1e-4, 100.0
MAP_RESOLUTION = (
    lambda v: _num(v) and MIN_RESOLUTION_M < v <= MAX_RESOLUTION_M,
    f"a cell size in ({MIN_RESOLUTION_M:g}, {MAX_RESOLUTION_M:g}] m",
)

RANGES: dict[str, dict[str, tuple]] = {
    "SourceConfig": {
        "source_type": registered(SOURCE_KINDS, nullable=True),
        "intrinsics": optional(numbers(4)),
        "sync_tolerance_s": NON_NEGATIVE,
        "stride": AT_LEAST_1,
        "max_frames": optional(AT_LEAST_1),
        "min_translation_m": NON_NEGATIVE,
        "min_rotation_deg": NON_NEGATIVE,
        "extrinsic": (
            lambda v: v is None or isinstance(v, str | Path) or numbers(7)[0](v),
            "7 numbers x,y,z,qx,qy,qz,qw or a file",
        ),
    },
    "FusionConfig": {
        "voxel_size_m": POSITIVE,
        "min_depth_m": NON_NEGATIVE,
        "max_depth_m": POSITIVE,
        "min_points_per_voxel": AT_LEAST_1,
        "outlier_nb_neighbors": COUNT,
        "outlier_std_ratio": POSITIVE,
        "tsdf_trunc_voxels": POSITIVE,
    },
    "ExportConfig": {
        "shard_frames": AT_LEAST_1,
        "lookahead_frames": numbers(None, AT_LEAST_1),
        "goal_distance_m": numbers(2, POSITIVE),
        "goals_per_frame": AT_LEAST_1,
        "goal_max_bearing_deg": (lambda v: _num(v) and 0 < v <= 180, "a number in (0, 180]"),
        "val_fraction": (lambda v: _num(v) and 0 <= v < 1, "a number in [0, 1)"),
        "segment_frames": AT_LEAST_1,
        "guard_frames": COUNT,
        "seed": COUNT,
        "image_size": optional(
            numbers(
                2, (lambda v: _int(v) and 1 <= v <= 16384, "an integer pixel count in [1, 16384]")
            )
        ),
        "format": registered(EXPORT_FORMATS),
    },
    "TerrainConfig": {
        "obstacle_height_m": NON_NEGATIVE,
        "robot_height_m": HEIGHT,
        "ground_quantile": FRACTION,
        "max_step_m": NON_NEGATIVE,
        "max_slope_rad": NON_NEGATIVE,
        "footprint_radius_m": POSITIVE,
        "gap_bridge_m": NON_NEGATIVE,
        "dropoff_search_m": NON_NEGATIVE,
        "ground_band_m": POSITIVE,
        "base_height_m": optional(FINITE),
    },
    "CostConfig": {
        "model": registered(COST_MODELS),
        "resolution_m": MAP_RESOLUTION,
        "robot_radius_m": NON_NEGATIVE,
        "clear_distance_m": NON_NEGATIVE,
        "inflation_m": POSITIVE,
        "obstacle_cost": POSITIVE,
        "unknown_cost": NON_NEGATIVE,
        "unknown_blur_m": NON_NEGATIVE,
        "iplanner_sigma_cells": NON_NEGATIVE,
        "iplanner_outlier_neighbors": COUNT,
        "iplanner_outlier_std": POSITIVE,
        "min_obstacle_points": AT_LEAST_1,
        "untraversable_cost": NON_NEGATIVE,
    },
    "MapConfig": {
        "esdf_3d_voxel_m": optional(POSITIVE),
        "esdf_3d_margin_m": NON_NEGATIVE,
        "frame": (lambda v: isinstance(v, str) and 0 < len(v) <= 256, "a frame name"),
    },
    "TrainConfig": {
        "epochs": AT_LEAST_1,
        "batch_size": AT_LEAST_1,
        "lr": POSITIVE,
        "weight_decay": NON_NEGATIVE,
        "lr_min_ratio": FRACTION,
        "warmup_steps": COUNT,
        "hard_weight": (lambda v: _num(v) and v >= 1, "a number >= 1"),
        "bev_cell_m": POSITIVE,
        "bev_forward_m": POSITIVE,
        "bev_lateral_m": POSITIVE,
        "image_size": numbers(
            2, (lambda v: _int(v) and 32 <= v <= 4096, "an integer >= 32 (at most 4096)")
        ),
        "workers": (lambda v: _int(v) and 0 <= v <= 64, "an integer in [0, 64]"),
        "max_steps": optional(AT_LEAST_1),
        "max_seconds": optional(POSITIVE),
        "seed": COUNT,
        "keypoints": AT_LEAST_1,
        "points_per_segment": AT_LEAST_1,
        "encoder_width": (lambda v: _int(v) and 4 <= v <= 1024, "an integer in [4, 1024]"),
        "alpha": NON_NEGATIVE,
        "delta": NON_NEGATIVE,
        "gamma": NON_NEGATIVE,
        "epsilon": NON_NEGATIVE,
        "collision_cost": optional(POSITIVE),
        "descent_slope": NON_NEGATIVE,
        "fear_horizon_m": POSITIVE,
        "max_depth_m": POSITIVE,
        "preview_samples": COUNT,
    },
    "WorldConfig": {
        "resolution_m": MAP_RESOLUTION,
        "obstacle_height_m": NON_NEGATIVE,
        "robot_height_m": POSITIVE,
        "floor_z_m": optional(FINITE),
        "margin_m": NON_NEGATIVE,
    },
    "EvalConfig": {
        "episodes": AT_LEAST_1,
        "seed": COUNT,
        "replan_distance_m": POSITIVE,
        "goal_tolerance_m": POSITIVE,
        "max_steps": AT_LEAST_1,
        "distance_m": numbers(2, POSITIVE),
        "robot_radius_m": optional(POSITIVE),
        "obstacle_height_m": optional(NON_NEGATIVE),
        "robot_height_m": optional(POSITIVE),
        "resolution_m": MAP_RESOLUTION,
        "floor_z_m": optional(FINITE),
        "plan_margin_m": NON_NEGATIVE,
        "goal_horizon_m": NON_NEGATIVE,
        "depth_noise": NON_NEGATIVE,
        "dropout": (lambda v: _num(v) and 0 <= v < 1, "a number in [0, 1)"),
        "base_height_m": optional(FINITE),
        "figures": COUNT,
    },
}


@functools.cache
def _annotations(cls: type) -> dict[str, str]:
    return {
        f.name: f.type if isinstance(f.type, str) else repr(f.type) for f in dataclasses.fields(cls)
    }


@functools.cache
def choices(cls: type, name: str) -> tuple | None:
    """The values a ``Literal[...]`` field of config class ``cls`` may take (None for a field
    that is not a choice); read from the annotation text, so nothing is imported."""
    annotation = _annotations(cls).get(name, "")
    if "Literal[" not in annotation:
        return None
    tree = ast.parse(annotation, mode="eval")
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Subscript)
            and isinstance(node.value, ast.Name)
            and node.value.id == "Literal"
        ):
            items = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
            return tuple(ast.literal_eval(item) for item in items)
    return None


def rule(cls: type, name: str) -> tuple | None:
    """(test, description) of field ``name`` of ``cls``: its range in :data:`RANGES`, or
    its choices; None when any value of the field's type will do."""
    found = RANGES.get(cls.__name__, {}).get(name)
    if found is not None:
        return found
    values = choices(cls, name)
    if values is None:
        return None
    text = f"one of {', '.join(map(str, values))}"
    if "None" in _annotations(cls)[name]:
        return (lambda v: v is None or v in values, f"{text} or null")
    return (lambda v: v in values, text)


def problem(cls: type, name: str, value: Any) -> str | None:
    """What is wrong with ``value`` for field ``name`` of ``cls`` ("must be ..., got ..."),
    or None when it is in range."""
    found = rule(cls, name)
    if found is None:
        return None
    ok, what = found
    try:
        good = ok(value)
    except (TypeError, ValueError):  # e.g. an unhashable value tested against the choices
        good = False
    return None if good else f"must be {what}, got {short_repr(value)}"


def check_ranges(cfg: Any, origin: str = "config") -> None:
    """Raise a ConfigError naming ``origin`` and the field when a setting of ``cfg`` (or of
    a config nested in it) is out of its range in :data:`RANGES`."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_ranges(value, f"{origin}: {f.name}")
        elif (wrong := problem(type(cfg), f.name, value)) is not None:
            raise ConfigError(f"{origin}: {f.name} {wrong}")


__all__ = [
    "RANGES",
    "ConfigBase",
    "CostConfig",
    "EvalConfig",
    "ExportConfig",
    "FusionConfig",
    "MapConfig",
    "SourceConfig",
    "TerrainConfig",
    "TrainConfig",
    "WorldConfig",
    "apply_overrides",
    "check_ranges",
    "choices",
    "expanded_size",
    "load_config_file",
    "problem",
    "rule",
    "to_dict",
]
