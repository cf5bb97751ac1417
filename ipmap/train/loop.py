"""``ipmap train``: imperative learning on an ipmap dataset (no labels: the map is the teacher)."""

from __future__ import annotations

import hashlib
import json
import math
import re
import time
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from torch.utils.data import DataLoader, WeightedRandomSampler

from ipmap import __version__
from ipmap.atomic import read_owner, replacing
from ipmap.config import apply_overrides
from ipmap.dataset import validate
from ipmap.dataset.goals import collision_cost
from ipmap.dataset.writer import is_dataset
from ipmap.errors import ConfigError, DataError, setting
from ipmap.formats.iplanner_text import write_text_atomic
from ipmap.train.config import TrainConfig
from ipmap.train.cost import CostField, to_world
from ipmap.train.data import PlannerDataset
from ipmap.train.loss import PathCost, path_cost, sample_costs
from ipmap.train.model import PlannerNet
from ipmap.train.preview import write_previews
from ipmap.train.spline import Spline

TERMS = ("total", "obstacle", "goal", "motion", "fear")
#: TrainConfig fields that shape the network: a resumed run must keep them.
ARCHITECTURE = (
    "keypoints",
    "encoder_width",
    "straight_prior",
    "goal_channel",
    "image_size",
    "input",
    "bev_cell_m",
    "bev_forward_m",
    "bev_lateral_m",
)


def pick_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{setting('device', 'cuda')}: no CUDA device is available")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def default_collision_cost(dataset: PlannerDataset) -> float:
    """The maps' collision threshold (see :func:`ipmap.dataset.goals.collision_cost`)."""

    return min(collision_cost(dataset.reader.cost_map(k)) for k in range(len(dataset.reader.envs)))


def check_dataset(root: Path) -> None:
    problems, _ = validate(root)
    if problems:
        raise DataError(
            f"{root}: the dataset fails validation ({len(problems)} problem(s), "
            f"first: {problems[0]}); run 'ipmap validate {root}'"
        )


class Planner:
    """Network + spline + cost fields: what both training and prediction need."""

    def __init__(self, cfg: TrainConfig, device: torch.device, fields: list[CostField]):
        self.cfg, self.device, self.fields = cfg, device, fields
        grid = cfg.bev_grid()
        self.net = PlannerNet(
            cfg.keypoints,
            cfg.encoder_width,
            cfg.max_depth_m,
            cfg.straight_prior,
            cast(tuple[int, int], tuple(cfg.image_size)),
            cfg.goal_channel,
            None if grid is None else (grid.channels, *grid.shape),
        ).to(device)
        self.spline = Spline(cfg.keypoints, cfg.points_per_segment)

    def run(
        self, batch: dict, mirror: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, PathCost]:
        """Predict and score a batch; ``mirror`` (bool per sample) flips those samples' input
        left-right and their predicted key points back, so the cost is the real world's."""
        b = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        depth, goal, angle, bev = b["depth"], b["goal"], b.get("goal_angle"), b.get("bev")
        if mirror is not None:
            m = mirror.to(self.device)[:, None, None, None]
            depth = torch.where(m, depth.flip(-1), depth)
            if angle is not None:  # mirrored world: angles change sign, columns swap
                angle = torch.where(m, -angle.flip(-1), angle)
            if bev is not None:  # the grid's columns run along y
                bev = torch.where(m, bev.flip(-1), bev)
            flip = torch.ones(len(m), 1, 3, device=self.device)
            flip[m[:, 0, 0, 0], :, 1] = -1.0  # y (left) changes sign in the planning frame
            goal = goal * flip[:, 0]
        kp, fear = self.net(depth, goal, angle, bev)
        if mirror is not None:
            kp = kp * flip
        path = self.spline(kp)
        cost = path_cost(
            path, fear, b["goal"], b["T_world_base"], b["env_id"], self.fields, self.cfg
        )
        return path, fear, cost


def straight_line(goal: torch.Tensor, n_points: int) -> torch.Tensor:
    """(B, n_points, 3) evenly spaced points from the start (origin) to each goal (B, 3): the
    baseline every path is compared with."""
    frac = torch.linspace(0, 1, n_points, device=goal.device, dtype=goal.dtype)
    return frac[None, :, None] * goal[:, None, :]


def straight_line_cost(
    ds: PlannerDataset, fields: list[CostField], cfg: TrainConfig
) -> torch.Tensor:
    """(N,) obstacle cost of the straight line from start to goal of every sample, from the
    dataset's index alone (no image is read)."""
    r = ds.reader
    goals, poses = np.zeros((len(r), 3), np.float32), np.zeros((len(r), 4, 4), np.float32)
    for k, env in enumerate(r.envs):
        sel = r.sample_env == k
        rows = r.sample_row[sel]
        goals[sel] = env.goal_start[rows]
        poses[sel] = env.T_world_base[env.start_frame[rows]]
    device = fields[0].tensor.device if fields else torch.device("cpu")
    n_points = cfg.keypoints * cfg.points_per_segment + 1
    out = torch.zeros(len(r))
    for lo in range(0, len(r), 4096):
        g = torch.from_numpy(goals[lo : lo + 4096]).to(device)
        T = torch.from_numpy(poses[lo : lo + 4096]).to(device)
        env_id = torch.from_numpy(r.sample_env[lo : lo + 4096].astype(np.int64)).to(device)
        world = to_world(T, straight_line(g, n_points))
        out[lo : lo + 4096] = sample_costs(fields, env_id, world[..., :2]).sum(1).cpu()
    return out


def _loader(
    ds: PlannerDataset,
    cfg: TrainConfig,
    shuffle: bool,
    epoch: int,
    weights: torch.Tensor | None = None,
) -> DataLoader:
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
    sampler = None
    if shuffle and weights is not None:
        # torch types its weights as Sequence[float]; it takes a Tensor as well.
        sampler = WeightedRandomSampler(
            weights,  # type: ignore[arg-type]
            len(ds),
            replacement=True,
            generator=gen,
        )
        shuffle = False
    return DataLoader(
        ds,
        batch_size=cfg.batch_size,
        shuffle=shuffle,
        generator=gen,
        sampler=sampler,
        num_workers=cfg.workers,
        drop_last=False,
        persistent_workers=False,
        pin_memory=False,
    )


def lr_factor(cfg: TrainConfig, step: int, progress: float) -> float:
    """Learning-rate multiplier at ``step``, with ``progress`` in [0, 1] of the run done."""
    warm = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
    if cfg.lr_schedule == "constant":
        return warm
    lo = cfg.lr_min_ratio
    return warm * (lo + (1 - lo) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


CHECKPOINT_FORMAT = "ipmap.checkpoint/1"


def state_digest(obj) -> str:
    """SHA-256 of a checkpoint's content (every tensor's dtype, shape and bytes, every number
    and string, in a fixed order), stored in the checkpoint and checked when it is loaded: a
    damaged file must not train on silently."""
    h = hashlib.sha256()

    def walk(o) -> None:
        if isinstance(o, torch.Tensor):
            t = o.detach().cpu().contiguous().reshape(-1)
            h.update(f"T{t.dtype}{tuple(o.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes())
        elif isinstance(o, dict):
            h.update(f"D{len(o)}".encode())
            for k in sorted(o, key=lambda k: (type(k).__name__, str(k))):
                h.update(f"K{type(k).__name__}:{k!s}".encode())
                walk(o[k])
        elif isinstance(o, list | tuple):
            h.update(f"L{len(o)}".encode())
            for v in o:
                walk(v)
        else:
            h.update(f"V{type(o).__name__}:{o!r}".encode())

    walk(obj)
    return h.hexdigest()


def _save(path: Path, state: dict) -> None:
    state = {**state, "format": CHECKPOINT_FORMAT}
    state["sha256"] = state_digest(state)
    with replacing(path) as tmp:
        torch.save(state, tmp)


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[0][:160] if lines else type(exc).__name__


def checkpoint_path(run_dir: Path, checkpoint: str) -> Path:
    """RUN_DIR/<checkpoint>.pt; ``best`` falls back to last.pt only where no best.pt exists
    (a run stopped before its first validation), never past something else of that name."""
    path = Path(run_dir) / f"{checkpoint}.pt"
    if checkpoint == "best" and not path.exists() and not path.is_symlink():
        return Path(run_dir) / "last.pt"
    return path


def load_checkpoint(path: Path, device: torch.device) -> dict:
    """A checkpoint ipmap wrote (plain tensors, numbers and strings: never unpickles objects),
    checked against its stored SHA-256 and for the keys training and prediction use."""
    import zipfile

    path = Path(path)
    if path.exists() and not path.is_file():
        raise ConfigError(f"{path}: not a file (a checkpoint is one file torch.save wrote)")
    if not path.is_file():
        raise ConfigError(f"{path}: no checkpoint")
    if path.stat().st_size == 0:
        raise DataError(f"{path}: empty file, not a checkpoint")
    if not zipfile.is_zipfile(path):
        raise DataError(f"{path}: not a PyTorch checkpoint (not the zip archive torch.save writes)")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises several types for damaged or foreign files
        if "Weights only load failed" in str(exc):  # torch's long advice, cut mid-sentence
            raise DataError(
                f"{path}: not an ipmap checkpoint (it holds Python objects other "
                f"than tensors and plain values; ipmap never unpickles them)"
            ) from None
        raise DataError(f"{path}: not a PyTorch checkpoint ({_first_line(exc)})") from None
    if not isinstance(state, dict):
        raise DataError(
            f"{path}: not an ipmap checkpoint (a {type(state).__name__}, not a mapping)"
        )
    if state.get("format") != CHECKPOINT_FORMAT or not isinstance(state.get("sha256"), str):
        raise DataError(
            f"{path}: not an ipmap checkpoint (no {CHECKPOINT_FORMAT} format and checksum)"
        )
    stored = state.pop("sha256")
    if state_digest(state) != stored:
        raise DataError(f"{path}: checksum does not match the content (the file is damaged)")
    model, opt = state.get("model"), state.get("optimizer")
    if not isinstance(model, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in model.items()
    ):
        raise DataError(f"{path}: 'model' is not a mapping of parameter names to tensors")
    if not (
        isinstance(opt, dict)
        and isinstance(opt.get("state"), dict)
        and isinstance(opt.get("param_groups"), list)
    ):
        raise DataError(f"{path}: 'optimizer' is not an optimizer state")
    for key, kind in (("epoch", int), ("step", int), ("best_val", float), ("config", str)):
        if not isinstance(state.get(key), kind) or isinstance(state.get(key), bool):
            raise DataError(f"{path}: {key!r} missing or not a {kind.__name__}")
    return state


def load_weights(
    module: torch.nn.Module | torch.optim.Optimizer, state: dict, path: Path, what: str
) -> None:
    """``module.load_state_dict(state)`` with a one-line error naming the checkpoint."""
    try:
        module.load_state_dict(state)
    except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as exc:
        raise DataError(
            f"{path}: the {what} state does not fit this run's network ({_first_line(exc)})"
        ) from None


def resume_config(run_dir: Path, given: dict) -> TrainConfig:
    """The settings of the run in ``run_dir`` (its ``config.json``), with ``given`` (the
    options the user named) applied; an option that would change the network is refused."""
    recorded = read_run_config(Path(run_dir))
    for name, value in given.items():
        if name in ARCHITECTURE:
            mine = json.loads(json.dumps(value))
            theirs = json.loads(json.dumps(getattr(recorded, name)))
            if mine != theirs:
                raise ConfigError(
                    f"{run_dir}: {setting('resume', True)} with "
                    f"{setting(name, mine)}, but the run was trained with "
                    f"{theirs}; leave the option out"
                )
    return replace(recorded, **given, resume=True)


def read_run_config(run_dir: Path) -> TrainConfig:
    """The TrainConfig a run recorded in ``config.json``, type- and range-checked."""

    path = run_dir / "config.json"
    try:
        run_config = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as exc:
        raise ConfigError(f"{run_dir}: not a training run ({_first_line(exc)})") from None
    raw = run_config.get("train_config") if isinstance(run_config, dict) else None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: 'train_config' missing or not a mapping")
    known = {f.name for f in fields(TrainConfig)}
    cfg = apply_overrides(
        TrainConfig(), {k: v for k, v in raw.items() if k in known}, f"{path}: train_config"
    )
    cfg.validate(f"{path}: train_config")
    return cfg


@torch.no_grad()
def evaluate(planner: Planner, loader: DataLoader) -> dict:
    planner.net.eval()
    sums = dict.fromkeys(TERMS, 0.0)
    n = correct = collide = straight_collide = 0
    for batch in loader:
        path, fear, c = planner.run(batch)
        k = len(fear)
        for t in TERMS:
            sums[t] += float(getattr(c, t).sum())
        correct += int(((fear > 0.5).float() == c.fear_label).sum())
        collide += int(c.collides.sum())
        # The straight line from start to goal, sampled like the path, as the baseline.
        line = straight_line(batch["goal"].to(path.device), path.shape[1])
        lc = path_cost(
            line,
            fear,
            batch["goal"].to(path.device),
            batch["T_world_base"].to(path.device),
            batch["env_id"].to(path.device),
            planner.fields,
            planner.cfg,
        )
        straight_collide += int(lc.collides.sum())
        n += k
    planner.net.train()
    if n == 0:
        return {}
    out = {t: sums[t] / n for t in TERMS}
    out.update(
        {
            "fear_accuracy": correct / n,
            "collision_fraction": collide / n,
            "straight_line_collision_fraction": straight_collide / n,
            "samples": n,
        }
    )
    return out


#: What a run writes in its folder: only these are replaced by ``--overwrite``.
RUN_FILES = ("config.json", "metrics.jsonl", "last.pt", "best.pt")
_PREVIEW = re.compile(r"^epoch_\d{3,}\.png$")


def _check_not_other_output(run_dir: Path) -> None:
    """A run never goes into a dataset or a folder another ipmap command owns (a map, an
    iPlanner folder): its files would be mixed with theirs, and --overwrite delete them."""

    if not run_dir.is_dir():
        return
    record = read_owner(run_dir)
    kind = "dataset" if is_dataset(run_dir) else (record or {}).get("kind")
    if record is not None or kind is not None:
        raise ConfigError(
            f"{run_dir}: is an ipmap {kind or 'output'} folder; write the "
            f"training run into a folder of its own"
        )


def _claim_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to train over an existing run unless it is resumed or ``overwrite`` is given;
    then remove only the old run's own files (a new run must not inherit its best.pt or
    previews), never anything else, never through a link."""
    _check_not_other_output(run_dir)
    previews = run_dir / "previews"
    old = [run_dir / n for n in RUN_FILES if (run_dir / n).exists()]
    if previews.is_dir() and not previews.is_symlink():
        old += [p for p in previews.iterdir() if _PREVIEW.match(p.name)]
    if not old or resume:
        return
    if not overwrite:
        raise ConfigError(
            f"{run_dir}: already holds a training run ({old[0].name}); use "
            f"{setting('resume', True)} to continue it or "
            f"{setting('overwrite', True)} to replace it"
        )
    for p in old:
        if p.is_file() and not p.is_symlink():
            p.unlink()


def train(
    dataset_dir: Path,
    run_dir: Path,
    cfg: TrainConfig | None = None,
    progress_factory=None,
    log=print,
    overwrite: bool = False,
) -> dict:
    """Train a planner on ``dataset_dir``; checkpoints, metrics and previews go to ``run_dir``
    (an existing run there is continued with ``cfg.resume``, replaced with ``overwrite``,
    and refused otherwise)."""

    cfg = cfg or TrainConfig()
    cfg.validate()
    dataset_dir, run_dir = Path(dataset_dir), Path(run_dir)
    if run_dir.is_symlink() or (run_dir.exists() and not run_dir.is_dir()):
        raise ConfigError(f"{run_dir}: not a folder (a run is written into a folder of its own)")
    if cfg.resume and overwrite:
        raise ConfigError(f"{setting('resume', True)} and {setting('overwrite', True)}: choose one")
    _claim_run_dir(run_dir, cfg.resume, overwrite)
    check_dataset(dataset_dir)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    device = pick_device(cfg.device)
    train_ds = PlannerDataset(
        dataset_dir, "train", cfg.image_size, cfg.max_depth_m, cfg.goal_channel, cfg.bev_grid()
    )
    val_ds = PlannerDataset(
        dataset_dir, "val", cfg.image_size, cfg.max_depth_m, cfg.goal_channel, cfg.bev_grid()
    )
    if len(train_ds) == 0:
        raise DataError(f"{dataset_dir}: the training split is empty")
    if cfg.collision_cost is None:
        cfg = replace(cfg, collision_cost=default_collision_cost(train_ds))
    threshold = cfg.collision_cost
    assert threshold is not None
    fields = [
        CostField(train_ds.reader.cost_map(k), device, cfg.sampling, cfg.descent_slope, threshold)
        for k in range(len(train_ds.reader.envs))
    ]
    planner = Planner(cfg, device, fields)
    opt = torch.optim.AdamW(planner.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    weights = None
    if cfg.hard_weight > 1:
        hard = straight_line_cost(train_ds, fields, cfg) > 0
        weights = 1.0 + (cfg.hard_weight - 1.0) * hard.double()
        if log is not None:
            log(
                f"hard samples (straight line through cost): {float(hard.double().mean()):.1%}"
                f", drawn {cfg.hard_weight:g}x as often"
            )
    run_dir.mkdir(parents=True, exist_ok=True)
    metrics_path = run_dir / "metrics.jsonl"
    start_epoch, step, best = 0, 0, math.inf
    last = run_dir / "last.pt"
    if cfg.resume:
        if not last.is_file():
            raise ConfigError(f"{run_dir}: {setting('resume', True)} but there is no last.pt")
        state = load_checkpoint(last, device)
        try:
            saved = json.loads(state["config"])
        except ValueError:
            saved = None
        if not isinstance(saved, dict):
            raise DataError(f"{last}: 'config' is not a JSON mapping")
        for name in ARCHITECTURE:
            mine = json.loads(json.dumps(getattr(cfg, name)))
            if name in saved and saved[name] != mine:
                raise ConfigError(
                    f"{run_dir}: {setting('resume', True)} with "
                    f"{setting(name, mine)}, but the run was trained with "
                    f"{saved[name]}; give the same option"
                )
        load_weights(planner.net, state["model"], last, "model")
        load_weights(opt, state["optimizer"], last, "optimizer")
        start_epoch, step, best = state["epoch"] + 1, state["step"], state["best_val"]
    elif metrics_path.exists():
        metrics_path.unlink()  # a fresh run does not append to an old one's metrics
    run_config = {
        "ipmap_version": __version__,
        "dataset": str(dataset_dir),
        "train_config": asdict(cfg),
        "device": str(device),
        "torch_version": torch.__version__,
        "environments": [e.name for e in train_ds.reader.envs],
    }
    write_text_atomic(run_dir / "config.json", json.dumps(run_config, indent=1, default=str))
    t0 = time.perf_counter()
    load_s = 0.0
    aug_gen = torch.Generator().manual_seed(cfg.seed + 7919 * start_epoch)
    epoch = start_epoch - 1
    done = False
    for epoch in range(start_epoch, cfg.epochs):
        planner.net.train()
        sums = dict.fromkeys(TERMS, 0.0)
        seen = 0
        loader = _loader(train_ds, cfg, True, epoch, weights)
        bar = (
            progress_factory(len(loader), f"epoch {epoch + 1}/{cfg.epochs}", "step")
            if progress_factory
            else None
        )
        t_wait = time.perf_counter()
        for i, batch in enumerate(loader):
            load_s += time.perf_counter() - t_wait
            fractions = [(epoch + i / len(loader)) / cfg.epochs]
            if cfg.max_steps is not None:
                fractions.append(step / cfg.max_steps)
            if cfg.max_seconds is not None:
                fractions.append((time.perf_counter() - t0) / cfg.max_seconds)
            for group in opt.param_groups:
                group["lr"] = cfg.lr * lr_factor(cfg, step, max(fractions))
            mirror = torch.rand(len(batch["goal"]), generator=aug_gen) < 0.5 if cfg.mirror else None
            _, _, c = planner.run(batch, mirror)
            loss = c.total.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            k = len(c.total)
            for t in TERMS:
                sums[t] += float(getattr(c, t).detach().sum())
            seen += k
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{sums['total'] / seen:.3f}")
            if (cfg.max_steps is not None and step >= cfg.max_steps) or (
                cfg.max_seconds is not None and time.perf_counter() - t0 >= cfg.max_seconds
            ):
                done = True
                break
            t_wait = time.perf_counter()
        if bar is not None:
            bar.close()
        val = evaluate(planner, _loader(val_ds, cfg, False, 0)) if len(val_ds) else {}
        record: dict[str, Any] = {
            "epoch": epoch + 1,
            "step": step,
            "train": {t: sums[t] / max(seen, 1) for t in TERMS},
            "val": val,
            "seconds": round(time.perf_counter() - t0, 2),
        }
        with open(metrics_path, "a") as f:
            f.write(json.dumps(record) + "\n")
        score = val.get("total", record["train"]["total"])
        state = {
            "model": planner.net.state_dict(),
            "optimizer": opt.state_dict(),
            "epoch": epoch,
            "step": step,
            "best_val": min(best, score),
            "config": json.dumps(asdict(cfg), default=str),
        }
        _save(last, state)
        if score < best:
            best = score
            _save(run_dir / "best.pt", state)
        if len(val_ds) and cfg.preview_samples > 0:
            write_previews(
                planner,
                val_ds,
                run_dir / "previews" / f"epoch_{epoch + 1:03d}.png",
                cfg.preview_samples,
            )
        if log is not None:
            v = (
                (
                    f", val {val['total']:.3f}, collisions {val['collision_fraction']:.1%} "
                    f"(straight lines {val['straight_line_collision_fraction']:.1%})"
                )
                if val
                else ""
            )
            log(f"epoch {epoch + 1}: train {record['train']['total']:.3f}{v}")
        if done:
            break
    seconds = time.perf_counter() - t0
    return {
        "run": str(run_dir),
        "epochs_done": epoch + 1,
        "steps": step,
        "device": str(device),
        "best_val_total": None if math.isinf(best) else round(best, 4),
        "train_samples": len(train_ds),
        "val_samples": len(val_ds),
        "seconds": round(seconds, 2),
        "data_loading_share": round(load_s / seconds, 3) if seconds > 0 else None,
    }


def load_planner(
    run_dir: Path,
    dataset_dir: Path,
    checkpoint: str = "best",
    device: str = "cpu",
    split: str | None = "val",
) -> tuple[Planner, PlannerDataset, TrainConfig]:
    """A trained planner from RUN_DIR (config + checkpoint) on the maps of DATASET_DIR."""
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    dev = pick_device(device)
    path = checkpoint_path(run_dir, checkpoint)
    state = load_checkpoint(path, dev)
    check_dataset(Path(dataset_dir))
    ds = PlannerDataset(
        dataset_dir, split, cfg.image_size, cfg.max_depth_m, cfg.goal_channel, cfg.bev_grid()
    )
    fields = [
        CostField(ds.reader.cost_map(k), dev, cfg.sampling) for k in range(len(ds.reader.envs))
    ]
    planner = Planner(cfg, dev, fields)
    load_weights(planner.net, state["model"], path, "model")
    planner.net.eval()
    return planner, ds, cfg


__all__ = [
    "Planner",
    "evaluate",
    "load_checkpoint",
    "load_planner",
    "lr_factor",
    "read_run_config",
    "resume_config",
    "state_digest",
    "train",
]
