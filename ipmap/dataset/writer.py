"""``export-dataset``: a recording and its cost map -> one environment of a sharded dataset."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ipmap import __version__
from ipmap.atomic import is_temp_name
from ipmap.config import ExportConfig, SourceConfig, to_dict
from ipmap.costmap import CostMap
from ipmap.dataset import schema
from ipmap.dataset.goals import (
    Goals,
    collision_cost,
    costmap_goals,
    heading_frames,
    iplanner_goals,
)
from ipmap.dataset.split import TRAIN, VAL, sample_split, split_frames
from ipmap.errors import DataError, InputError
from ipmap.frames import Sequence
from ipmap.iplanner_io import AtomicFolder, depth_as_millimetres, write_text_atomic
from ipmap.sources import open_source


def file_sha256(path: Path, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def default_env_name(source) -> str:
    p = Path(source[0] if isinstance(source, list | tuple) else source)
    name = p.name
    for suffix in (".bag", ".db3", ".mcap"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
    if name in ("seq-01", "depth", "") or name.startswith("seq-"):
        name = f"{p.resolve().parent.name}_{name}" if name else p.resolve().parent.name
    return "".join(c if c.isalnum() or c in "_.-" else "_" for c in name) or "env"


@dataclass
class Plan:
    """Everything about an environment except the depth images."""

    T_world_plan: np.ndarray
    base_kind: str
    goals: Goals
    segment: np.ndarray
    frame_split: np.ndarray
    sample_split: np.ndarray
    dropped: dict
    camera: object
    """The stored images' camera (resized when ``image_size`` is set)."""


def plan_environment(seq: Sequence, cm: CostMap, cfg: ExportConfig) -> Plan:
    n = len(seq)
    if n < 2:
        raise DataError(f"{seq.path}: {n} frame(s); a training environment needs at least 2")
    if seq.T_world_base is not None:
        T_plan, base_kind = seq.T_world_base, "base"
    else:
        T_plan, base_kind = heading_frames(seq.T_world_cam), "camera_heading"
    inside = cm.grid.inside(cm.grid.cell_of(T_plan[:, :2, 3])).mean()
    if inside < 0.5:
        raise DataError(f"{seq.path}: only {inside:.0%} of the poses lie on the map; is it "
                        f"the map of this recording?")
    if cfg.goals == "iplanner":
        goals = iplanner_goals(T_plan, cfg.lookahead_frames)
    else:
        radius = float(cm.setting("cost", "robot_radius_m", 0.3))
        goals = costmap_goals(T_plan, cm, radius, cfg.goal_distance_m, cfg.goals_per_frame,
                              cfg.goal_max_bearing_deg, np.random.default_rng(cfg.seed + 1),
                              max_cost=collision_cost(cm))
    segment, frame_split = split_frames(n, cfg.val_fraction, cfg.split_by, cfg.segment_frames,
                                        cfg.seed)
    s_split, dropped_split = sample_split(goals.start_frame, goals.goal_frame, frame_split,
                                          cfg.guard_frames if cfg.split_by == "segment" else 0)
    camera = seq.camera
    if cfg.image_size is not None:
        h, w = cfg.image_size
        camera = camera.with_size(w, h)
    return Plan(T_plan, base_kind, goals, segment, frame_split, s_split,
                {**goals.dropped, **dropped_split}, camera)


def _write_shards(folder: Path, seq: Sequence, plan: Plan, cfg: ExportConfig, name: str,
                  progress=None, frame_hook=None) -> list[dict]:
    h5py = schema.h5py_filters()

    n = len(seq)
    cam = plan.camera
    size = (cam.width, cam.height)
    resize = size != (seq.camera.width, seq.camera.height)
    depths = seq.iter_depth()
    shards = []
    for s in range(math.ceil(n / cfg.shard_frames)):
        lo, hi = s * cfg.shard_frames, min(n, (s + 1) * cfg.shard_frames)
        final = folder / schema.shard_name(s)
        part = folder / f".{final.name}.part"
        with h5py.File(part, "w") as f:
            f.attrs.update({"schema": schema.SCHEMA, "schema_version": schema.SCHEMA_VERSION,
                            "environment": name, "shard": s, "first_frame": lo,
                            "frames": hi - lo, "depth_scale_m": schema.DEPTH_SCALE_M})
            d = f.create_dataset("depth", (hi - lo, cam.height, cam.width), np.uint16,
                                 chunks=(1, cam.height, cam.width),
                                 **schema.compression_args(cfg.compression))
            d.attrs["units"] = "mm (0 = invalid)"
            for j in range(lo, hi):
                mm = depth_as_millimetres(next(depths), seq.camera)
                if resize:  # nearest: never blend a foreground edge with the background
                    mm = cv2.resize(mm, size, interpolation=cv2.INTER_NEAREST)
                d[j - lo] = mm
                if frame_hook is not None:
                    frame_hook(j)
                if progress is not None:
                    progress.update(1)
            f.create_dataset("timestamp_s", data=seq.timestamps_s[lo:hi])
            f.create_dataset("T_world_cam", data=seq.T_world_cam[lo:hi])
            f.create_dataset("T_world_base", data=plan.T_world_plan[lo:hi])
            f.create_dataset("source_index", data=seq.source_indices[lo:hi].astype(np.int64))
            f.create_dataset("frame_index", data=np.arange(lo, hi, dtype=np.int64))
        os.replace(part, final)
        shards.append({"file": f"{schema.ENVS}/{name}/{final.name}", "first_frame": lo,
                       "frames": hi - lo, "bytes": final.stat().st_size,
                       "sha256": file_sha256(final)})
    return shards


def _write_env_file(path: Path, seq: Sequence, cm: CostMap, plan: Plan, cfg: ExportConfig,
                    name: str, meta: dict) -> None:
    import h5py

    n = len(seq)
    part = path.with_name(f".{path.name}.part")
    g = plan.goals
    with h5py.File(part, "w") as f:
        f.attrs.update({"schema": schema.SCHEMA, "schema_version": schema.SCHEMA_VERSION,
                        "ipmap_version": __version__, "environment": name,
                        "base_kind": plan.base_kind, "goals": cfg.goals,
                        "metadata": json.dumps(meta, default=str)})
        cm.write_h5(f.create_group("map"), with_3d=False)
        cam = plan.camera
        c = f.create_group("camera")
        c.attrs.update({"width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy,
                        "cx": cam.cx, "cy": cam.cy, "depth_scale_m": schema.DEPTH_SCALE_M})
        c.create_dataset("K", data=cam.K)
        if seq.T_base_cam is not None:
            c.create_dataset("T_base_cam", data=seq.T_base_cam)
        fr = f.create_group("frames")
        rows = np.arange(n)
        fr.create_dataset("shard", data=(rows // cfg.shard_frames).astype(np.int32))
        fr.create_dataset("row", data=(rows % cfg.shard_frames).astype(np.int32))
        fr.create_dataset("timestamp_s", data=seq.timestamps_s)
        fr.create_dataset("T_world_cam", data=seq.T_world_cam)
        fr.create_dataset("T_world_base", data=plan.T_world_plan)
        fr.create_dataset("source_index", data=seq.source_indices.astype(np.int64))
        fr.create_dataset("segment", data=plan.segment.astype(np.int64))
        fr.create_dataset("split", data=plan.frame_split)
        keep = plan.sample_split >= 0
        sm = f.create_group("samples")
        sm.create_dataset("start_frame", data=g.start_frame[keep].astype(np.int64))
        sm.create_dataset("goal_frame", data=g.goal_frame[keep].astype(np.int64))
        sm.create_dataset("goal_start", data=g.goal_start[keep])
        sm.create_dataset("goal_world", data=g.goal_world[keep])
        split = plan.sample_split[keep]
        sm.create_dataset("split", data=split)
        sp = f.create_group("split")
        sp.create_dataset("train", data=np.flatnonzero(split == TRAIN).astype(np.int64))
        sp.create_dataset("val", data=np.flatnonzero(split == VAL).astype(np.int64))
    os.replace(part, path)


def _new_manifest() -> dict:
    return {"schema": schema.SCHEMA, "schema_version": schema.SCHEMA_VERSION,
            "ipmap_version": __version__, "environments": []}


def _write_manifest(root: Path, manifest: dict) -> None:
    envs = manifest["environments"]
    manifest["ipmap_version"] = __version__
    manifest["totals"] = {
        "environments": len(envs),
        "frames": sum(e["frames"] for e in envs),
        "samples_train": sum(e["samples"]["train"] for e in envs),
        "samples_val": sum(e["samples"]["val"] for e in envs),
        "shards": sum(len(e["shards"]) for e in envs),
        "bytes": sum(e["bytes"] for e in envs),
    }
    write_text_atomic(root / schema.MANIFEST, json.dumps(manifest, indent=1))


def _clean_stale(envs_dir: Path) -> None:
    """Folders of exports that were killed (never renamed into place) are not data."""
    if envs_dir.is_dir():
        for p in envs_dir.iterdir():
            if is_temp_name(p.name):
                shutil.rmtree(p, ignore_errors=True)


def export_environment(source, map_dir: Path, env_dir: Path, name: str,
                       src_cfg: SourceConfig | None = None, cfg: ExportConfig | None = None,
                       progress_factory=None, frame_hook=None) -> tuple[dict, dict]:
    """Write environment ``name`` (its shards and ``env.h5``) as the folder ``env_dir``,
    assembled under a temporary name and renamed into place. The manifest is the caller's:
    returns (manifest entry, summary); the entry's paths are those under ``envs/<name>/``."""
    t0 = time.perf_counter()
    src_cfg = src_cfg or SourceConfig()
    cfg = cfg or ExportConfig()
    cfg.validate()
    name = schema.check_env_name(name)
    env_dir = Path(env_dir)
    cm = CostMap.load(map_dir)
    seq = open_source(source, src_cfg)
    plan = plan_environment(seq, cm, cfg)
    env_dir.parent.mkdir(parents=True, exist_ok=True)
    meta = {"ipmap_version": __version__, "source": seq.describe(),
            "source_config": to_dict(src_cfg), "export_config": to_dict(cfg),
            "map": str(Path(map_dir)), "map_metadata": cm.metadata}
    bar = progress_factory(len(seq), f"export {name}") if progress_factory else None
    try:
        with AtomicFolder(env_dir, overwrite=True) as tmp:
            shards = _write_shards(tmp, seq, plan, cfg, name, bar, frame_hook)
            _write_env_file(tmp / schema.ENV_FILE, seq, cm, plan, cfg, name, meta)
    finally:
        if bar is not None:
            bar.close()
    env_path = env_dir / schema.ENV_FILE
    n_train = int((plan.sample_split == TRAIN).sum())
    n_val = int((plan.sample_split == VAL).sum())
    dropped = {**seq.dropped, **{f"samples: {k}": v for k, v in plan.dropped.items()}}
    entry = {
        "name": name,
        "env_file": f"{schema.ENVS}/{name}/{schema.ENV_FILE}",
        "env_sha256": file_sha256(env_path),
        "env_bytes": env_path.stat().st_size,
        "frames": len(seq),
        "samples": {"train": n_train, "val": n_val},
        "image_size": [plan.camera.height, plan.camera.width],
        "goals": cfg.goals,
        "base_kind": plan.base_kind,
        "shards": shards,
        "bytes": sum(s["bytes"] for s in shards) + env_path.stat().st_size,
        "source": seq.describe(),
        "map": str(Path(map_dir)),
        "config": {"source": to_dict(src_cfg), "export": to_dict(cfg)},
        "dropped": dropped,
        "ipmap_version": __version__,
    }
    seconds = time.perf_counter() - t0
    summary = {
        "environment": name, "frames": len(seq),
        "shards": len(shards), "samples_train": n_train, "samples_val": n_val,
        "image_size": f"{plan.camera.height}x{plan.camera.width}", "goals": cfg.goals,
        "planning_frame": plan.base_kind, "dropped": dropped,
        "megabytes": round(entry["bytes"] / 1e6, 2), "seconds": round(seconds, 3),
        "frames_per_s": round(len(seq) / seconds, 1) if seconds > 0 else None,
    }
    return entry, summary


def load_manifest(out_dir: Path) -> dict:
    """The dataset's manifest, or a new empty one when there is no dataset yet."""
    out_dir = Path(out_dir)
    return (schema.read_manifest(out_dir) if (out_dir / schema.MANIFEST).exists()
            else _new_manifest())


def write_manifest(out_dir: Path, environments: list[dict], extra: dict | None = None) -> None:
    """Write the manifest of ``environments`` (entries of :func:`export_environment`) with
    totals, atomically: the one step that makes a set of environment folders a dataset."""
    manifest = {**_new_manifest(), **(extra or {}), "environments": list(environments)}
    _write_manifest(Path(out_dir), manifest)


def export_dataset(source, map_dir: Path, out_dir: Path, src_cfg: SourceConfig | None = None,
                   cfg: ExportConfig | None = None, progress_factory=None,
                   frame_hook=None) -> dict:
    """Add (or with ``overwrite`` replace) one environment in the dataset at ``out_dir``."""
    src_cfg = src_cfg or SourceConfig()
    cfg = cfg or ExportConfig()
    cfg.validate()
    out_dir = Path(out_dir)
    name = schema.check_env_name(cfg.env_name or default_env_name(source))
    if cfg.format == "iplanner":
        from ipmap.dataset.iplanner_export import export_iplanner

        return export_iplanner(source, map_dir, CostMap.load(map_dir), out_dir, name, src_cfg,
                               cfg, progress_factory)
    manifest = load_manifest(out_dir)
    if any(e["name"] == name for e in manifest["environments"]) and not cfg.overwrite:
        raise InputError(f"{out_dir}: environment {name!r} already exists (use --overwrite to "
                         f"replace it, or --env-name for another)")
    _clean_stale(out_dir / schema.ENVS)
    entry, summary = export_environment(source, map_dir, out_dir / schema.ENVS / name, name,
                                        src_cfg, cfg, progress_factory, frame_hook)
    manifest["environments"] = [e for e in manifest["environments"] if e["name"] != name]
    manifest["environments"].append(entry)
    _write_manifest(out_dir, manifest)
    return {"dataset": str(out_dir), **summary}


__all__ = ["default_env_name", "export_dataset", "export_environment", "file_sha256",
           "load_manifest", "plan_environment", "write_manifest"]
