"""Training configuration (fields map 1:1 to ``ipmap train`` options)."""

from __future__ import annotations

from dataclasses import dataclass

from ipmap.errors import ConfigError


@dataclass
class TrainConfig:
    epochs: int = 10
    """Passes over the training split."""
    batch_size: int = 16
    """Samples per optimisation step."""
    lr: float = 1e-4
    """AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    lr_schedule: str = "constant"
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
    input: str = "depth"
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
    device: str = "auto"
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
    sampling: str = "bilinear"
    """Cost map interpolation at path points: ``bilinear`` or ``bicubic``."""
    preview_samples: int = 4
    """Validation samples drawn in each epoch's preview image."""

    def bev_grid(self):
        """The :class:`~ipmap.train.bev.BevGrid` of ``input = bev`` (None otherwise)."""
        if self.input != "bev":
            return None
        from ipmap.train.bev import BevGrid

        return BevGrid(self.bev_cell_m, self.bev_forward_m, self.bev_lateral_m)

    def validate(self) -> None:
        """Every range, up front; the message names the field."""
        import math

        def finite(*names: str, low: float = 0.0, strict: bool = False) -> list:
            out = []
            for name in names:
                v = getattr(self, name)
                ok = (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                      and (v > low if strict else v >= low))
                out.append((ok, f"{name} must be a finite number {'>' if strict else '>='} "
                                f"{low:g}, got {v!r}"))
            return out

        checks = [
            *finite("lr", "max_depth_m", "fear_horizon_m", strict=True),
            *finite("weight_decay", "descent_slope", "alpha", "delta", "gamma", "epsilon",
                    "lr_min_ratio"),
            (self.collision_cost is None or finite("collision_cost", strict=True)[0][0],
             f"collision_cost must be a positive number, got {self.collision_cost!r}"),
            (self.seed >= 0, f"seed must be >= 0, got {self.seed}"),
            (self.preview_samples >= 0, "preview samples must be >= 0"),
            (self.epochs >= 1, "epochs must be >= 1"),
            (self.batch_size >= 1, "batch size must be >= 1"),
            (self.lr > 0, "learning rate must be positive"),
            (self.lr_schedule in ("constant", "cosine"), "lr schedule: constant or cosine"),
            (0 <= self.lr_min_ratio <= 1, "lr min ratio must be in [0, 1]"),
            (self.warmup_steps >= 0, "warm-up steps must be >= 0"),
            (self.hard_weight >= 1, "hard-sample weight must be >= 1"),
            (len(self.image_size) == 2 and all(isinstance(v, int) for v in self.image_size)
             and min(self.image_size) >= 32,
             f"image size must be at least 32x32, got {self.image_size}"),
            (self.device in ("auto", "cpu", "cuda"), f"device {self.device!r}: auto, cpu or cuda"),
            (self.workers >= 0, "workers must be >= 0"),
            (self.max_steps is None or self.max_steps >= 1, "max steps must be >= 1"),
            (self.max_seconds is None or self.max_seconds > 0, "max seconds must be > 0"),
            (self.keypoints >= 1 and self.points_per_segment >= 1,
             "need at least one key point and one point per segment"),
            (self.encoder_width >= 4, "encoder width must be >= 4"),
            (self.sampling in ("bilinear", "bicubic"), "sampling: bilinear or bicubic"),
            (self.input in ("depth", "bev"), f"input {self.input!r}: depth or bev"),
            (self.input != "bev" or not self.goal_channel,
             "the goal channel is for depth input (bev input draws the goal line itself)"),
            (self.bev_cell_m > 0 and self.bev_forward_m >= 8 * self.bev_cell_m
             and self.bev_lateral_m >= 8 * self.bev_cell_m,
             "bev grid: cell > 0 and at least 8 cells each way"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(msg)


__all__ = ["TrainConfig"]
