"""``export-dataset``: a recording and its cost map -> one environment of a sharded dataset."""

from __future__ import annotations

import json
import math
import os
import re
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ipmap import __version__
from ipmap.atomic import (
    AtomicFolder,
    DirLock,
    check_replaceable,
    foreign_entries,
    is_empty,
    leftover_of,
    read_owner,
    refuse_link,
    remove_tree,
    swap_in,
    temp_path,
    write_owner,
)
from ipmap.cache import file_sha256
from ipmap.config import ExportConfig, SourceConfig, to_dict
from ipmap.dataset import schema
from ipmap.dataset.goals import (
    Goals,
    collision_cost,
    costmap_goals,
    heading_frames,
    lookahead_goals,
)
from ipmap.dataset.split import TRAIN, VAL, sample_split, split_frames
from ipmap.errors import DataError, InputError, setting
from ipmap.formats.iplanner_text import depth_as_millimetres, write_text_atomic
from ipmap.frames import Sequence
from ipmap.geometry.camera import Camera
from ipmap.maps.costmap import CostMap
from ipmap.registry import EXPORT_FORMATS
from ipmap.sources import open_source

#: Where new environment folders wait, complete, until they are swapped into ``envs/``.
STAGING = ".staging"
_SHARD = re.compile(r"^shard-\d{5}\.h5$")


def env_folder_own(rel: str) -> bool:
    """Names ipmap writes in an environment folder (an ``env.h5`` and its shards)."""
    return rel == schema.ENV_FILE or _SHARD.match(rel) is not None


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
    camera: Camera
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
        raise DataError(
            f"{seq.path}: only {inside:.0%} of the poses lie on the map; is it "
            f"the map of this recording?"
        )
    if cfg.goals == "iplanner":
        goals = lookahead_goals(T_plan, cfg.lookahead_frames)
    else:
        radius = float(cm.setting("cost", "robot_radius_m", 0.3))
        goals = costmap_goals(
            T_plan,
            cm,
            radius,
            cfg.goal_distance_m,
            cfg.goals_per_frame,
            cfg.goal_max_bearing_deg,
            np.random.default_rng(cfg.seed + 1),
            max_cost=collision_cost(cm),
        )
    segment, frame_split = split_frames(
        n, cfg.val_fraction, cfg.split_by, cfg.segment_frames, cfg.seed
    )
    s_split, dropped_split = sample_split(
        goals.start_frame,
        goals.goal_frame,
        frame_split,
        cfg.guard_frames if cfg.split_by == "segment" else 0,
    )
    camera = seq.camera
    if cfg.image_size is not None:
        h, w = cfg.image_size
        camera = camera.with_size(w, h)
    return Plan(
        T_plan,
        base_kind,
        goals,
        segment,
        frame_split,
        s_split,
        {**goals.dropped, **dropped_split},
        camera,
    )


def _write_shards(
    folder: Path,
    seq: Sequence,
    plan: Plan,
    cfg: ExportConfig,
    name: str,
    progress=None,
    frame_hook=None,
) -> list[dict]:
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
            f.attrs.update(
                {
                    "schema": schema.SCHEMA,
                    "schema_version": schema.SCHEMA_VERSION,
                    "environment": name,
                    "shard": s,
                    "first_frame": lo,
                    "frames": hi - lo,
                    "depth_scale_m": schema.DEPTH_SCALE_M,
                }
            )
            d = f.create_dataset(
                "depth",
                (hi - lo, cam.height, cam.width),
                np.uint16,
                chunks=(1, cam.height, cam.width),
                **schema.compression_args(cfg.compression),
            )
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
        shards.append(
            {
                "file": f"{schema.ENVS}/{name}/{final.name}",
                "first_frame": lo,
                "frames": hi - lo,
                "bytes": final.stat().st_size,
                "sha256": file_sha256(final),
            }
        )
    return shards


def _write_env_file(
    path: Path, seq: Sequence, cm: CostMap, plan: Plan, cfg: ExportConfig, name: str, meta: dict
) -> None:
    import h5py

    n = len(seq)
    part = path.with_name(f".{path.name}.part")
    g = plan.goals
    with h5py.File(part, "w") as f:
        f.attrs.update(
            {
                "schema": schema.SCHEMA,
                "schema_version": schema.SCHEMA_VERSION,
                "ipmap_version": __version__,
                "environment": name,
                "base_kind": plan.base_kind,
                "goals": cfg.goals,
                "metadata": json.dumps(meta, default=str),
            }
        )
        cm.write_h5(f.create_group("map"), with_3d=False)
        cam = plan.camera
        c = f.create_group("camera")
        c.attrs.update(
            {
                "width": cam.width,
                "height": cam.height,
                "fx": cam.fx,
                "fy": cam.fy,
                "cx": cam.cx,
                "cy": cam.cy,
                "depth_scale_m": schema.DEPTH_SCALE_M,
            }
        )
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


def new_manifest() -> dict:
    return {
        "schema": schema.SCHEMA,
        "schema_version": schema.SCHEMA_VERSION,
        "ipmap_version": __version__,
        "environments": [],
    }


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


def is_dataset(root: Path) -> bool:
    """Whether ``root`` is a dataset ipmap made (its manifest reads, or ipmap's owner record
    says so: a first export killed before its manifest was written)."""
    record = read_owner(root)
    if record is not None and record.get("kind") == "dataset":
        return True
    try:
        schema.read_manifest(root)
    except InputError:
        return False
    return True


def check_dataset_folder(root: Path) -> None:
    """Refuse to write a dataset into a folder that holds something else, or whose own
    subfolders are symbolic links (ipmap never deletes through a link)."""

    root = Path(root)
    if not root.exists():
        return
    if not root.is_dir():
        raise InputError(f"{root}: exists and is not a folder")
    if not is_empty(root) and not is_dataset(root):
        raise InputError(
            f"{root}: exists and is not an ipmap dataset (no readable "
            f"{schema.MANIFEST}); choose a new or empty folder"
        )
    for sub in (schema.ENVS, STAGING, schema.MANIFEST):
        refuse_link(root / sub)


def _env_sha(folder: Path) -> str | None:
    path = folder / schema.ENV_FILE
    return file_sha256(path) if path.is_file() and not path.is_symlink() else None


def recover_dataset(root: Path) -> None:
    """Undo what a killed writer left in the dataset ``root``, under its lock: an environment
    renamed aside is put back when the manifest still describes it (the kill came before the
    new manifest was written) and deleted when the manifest describes the new one; temporary
    and staging folders and half-written manifests are deleted. A folder no manifest lists
    is left alone (``validate`` flags it; exporting that name again replaces it)."""
    root = Path(root)
    envs = root / schema.ENVS
    refuse_link(envs)
    refuse_link(root / STAGING)
    try:
        manifest = schema.read_manifest(root) if (root / schema.MANIFEST).is_file() else {}
        listed = {e.get("name"): e for e in manifest.get("environments", []) if isinstance(e, dict)}
        readable = True
    except (InputError, AttributeError, TypeError):
        listed, readable = {}, False  # keep every folder: nothing says which are stale
    if envs.is_dir():
        for p in sorted(envs.iterdir()):
            info = leftover_of(p.name)
            if info is None or p.is_symlink():
                continue
            base, tag, _pid = info
            final = envs / base
            if tag == "tmp":
                remove_tree(p)
            elif not final.exists() and not final.is_symlink():
                os.rename(p, final)  # killed between the two renames of a swap
            elif readable:
                want = (listed.get(base) or {}).get("env_sha256")
                if want is not None and _env_sha(final) != want and _env_sha(p) == want:
                    # The new one was never committed: it goes, the old one comes back.
                    uncommitted = temp_path(final)
                    os.rename(final, uncommitted)
                    os.rename(p, final)
                    remove_tree(uncommitted)
                else:
                    remove_tree(p)
    remove_tree(root / STAGING)
    for p in root.iterdir():
        info = leftover_of(p.name)
        if info is not None and p.is_file() and not p.is_symlink():
            p.unlink()


@contextmanager
def open_dataset(root: Path):
    """Lock the dataset ``root`` (creating it), check that it is ipmap's and clear what
    killed writers left: the frame around every change of a dataset."""
    root = Path(root)
    check_dataset_folder(root)
    with DirLock(root, "dataset"):
        check_dataset_folder(root)
        recover_dataset(root)
        yield root


def commit_environments(
    root: Path, staged: dict[str, Path], manifest: dict, drop: list[str] | tuple[str, ...] = ()
) -> None:
    """Make ``manifest`` the dataset's, with the complete folders ``staged`` (name -> folder)
    as its environments: each is swapped in by rename, the manifest is written, and only
    then are the old copies and the ``drop`` environments (ones the old manifest listed)
    deleted. A kill at any point leaves each environment complete, old or new, and
    :func:`recover_dataset` makes the folders agree with the manifest again."""
    root = Path(root)
    envs = root / schema.ENVS
    refuse_link(envs)
    if read_owner(root) is None:  # before the first environment: it is ipmap's from now on
        write_owner(root, "dataset", [])
    envs.mkdir(parents=True, exist_ok=True)
    for name in staged:
        _check_env_replaceable(envs / name)
    asides = [swap_in(staged[name], envs / name) for name in sorted(staged)]
    _write_manifest(root, manifest)
    for aside in asides:
        if aside is not None:
            remove_tree(aside)
    keep = {e.get("name") for e in manifest["environments"] if isinstance(e, dict)}
    for name in drop:
        if not isinstance(name, str) or not schema.NAME_RE.fullmatch(name):
            continue  # not a name ipmap gives an environment: not a folder it made
        p = envs / name
        if (
            name not in keep
            and p.is_dir()
            and not p.is_symlink()
            and not foreign_entries(p, env_folder_own)
        ):
            remove_tree(p)


def _check_env_replaceable(path: Path) -> None:
    check_replaceable(path, True, env_folder_own)


def export_environment(
    source,
    map_dir: Path,
    env_dir: Path,
    name: str,
    src_cfg: SourceConfig | None = None,
    cfg: ExportConfig | None = None,
    progress_factory=None,
    frame_hook=None,
) -> tuple[dict, dict]:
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
    meta = {
        "ipmap_version": __version__,
        "source": seq.describe(),
        "source_config": to_dict(src_cfg),
        "export_config": to_dict(cfg),
        "map": str(Path(map_dir)),
        "map_metadata": cm.metadata,
    }
    bar = progress_factory(len(seq), f"export {name}") if progress_factory else None
    try:
        with AtomicFolder(env_dir, overwrite=True, own=env_folder_own, marker=False) as tmp:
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
        "environment": name,
        "frames": len(seq),
        "shards": len(shards),
        "samples_train": n_train,
        "samples_val": n_val,
        "image_size": f"{plan.camera.height}x{plan.camera.width}",
        "goals": cfg.goals,
        "planning_frame": plan.base_kind,
        "dropped": dropped,
        "megabytes": round(entry["bytes"] / 1e6, 2),
        "seconds": round(seconds, 3),
        "frames_per_s": round(len(seq) / seconds, 1) if seconds > 0 else None,
    }
    return entry, summary


def load_manifest(out_dir: Path) -> dict:
    """The dataset's manifest, or a new empty one when there is no dataset yet."""
    out_dir = Path(out_dir)
    return schema.read_manifest(out_dir) if (out_dir / schema.MANIFEST).exists() else new_manifest()


def write_manifest(out_dir: Path, environments: list[dict], extra: dict | None = None) -> None:
    """Write the manifest of ``environments`` (entries of :func:`export_environment`) with
    totals, atomically: the one step that makes a set of environment folders a dataset."""
    manifest = {**new_manifest(), **(extra or {}), "environments": list(environments)}
    _write_manifest(Path(out_dir), manifest)


def export_dataset(
    source,
    map_dir: Path,
    out_dir: Path,
    src_cfg: SourceConfig | None = None,
    cfg: ExportConfig | None = None,
    progress_factory=None,
    frame_hook=None,
) -> dict:
    """Add (or with ``overwrite`` replace) one environment in the dataset at ``out_dir``, in
    the export format ``cfg.format`` names (:data:`ipmap.registry.EXPORT_FORMATS`)."""
    src_cfg = src_cfg or SourceConfig()
    cfg = cfg or ExportConfig()
    cfg.validate()
    src_cfg.validate()  # before the map is read or the dataset locked
    out_dir = Path(out_dir)
    name = schema.check_env_name(cfg.env_name or default_env_name(source))
    return EXPORT_FORMATS.get(cfg.format).write(
        source, map_dir, out_dir, name, src_cfg, cfg, progress_factory, frame_hook
    )


def export_hdf5(
    source,
    map_dir: Path,
    out_dir: Path,
    name: str,
    src_cfg: SourceConfig,
    cfg: ExportConfig,
    progress_factory=None,
    frame_hook=None,
) -> dict:
    """Export format ``hdf5``: add environment ``name`` to the sharded dataset at
    ``out_dir`` (its manifest, and ``envs/<name>/`` with ``env.h5`` and depth shards)."""
    with open_dataset(out_dir):
        manifest = load_manifest(out_dir)
        if any(e["name"] == name for e in manifest["environments"]) and not cfg.overwrite:
            raise InputError(
                f"{out_dir}: environment {name!r} already exists (use "
                f"{setting('overwrite', True)} to replace it, or "
                f"{setting('env_name')} for another)"
            )
        _check_env_replaceable(out_dir / schema.ENVS / name)
        staging = out_dir / STAGING
        try:
            entry, summary = export_environment(
                source, map_dir, staging / name, name, src_cfg, cfg, progress_factory, frame_hook
            )
            manifest["environments"] = [e for e in manifest["environments"] if e["name"] != name]
            manifest["environments"].append(entry)
            commit_environments(out_dir, {name: staging / name}, manifest)
        finally:
            remove_tree(staging)
    return {"dataset": str(out_dir), **summary}


class HDF5Shards:
    """Export format ``hdf5``: ipmap's own sharded dataset (:func:`export_hdf5`)."""

    name = "hdf5"
    description = "ipmap's dataset: HDF5 depth shards and env.h5 per environment, a manifest"

    def write(
        self,
        source,
        map_dir: Path,
        out_dir: Path,
        name: str,
        src_cfg: SourceConfig,
        cfg: ExportConfig,
        progress_factory=None,
        frame_hook=None,
    ) -> dict:
        return export_hdf5(
            source, map_dir, out_dir, name, src_cfg, cfg, progress_factory, frame_hook
        )


EXPORT_FORMATS.register(HDF5Shards())


__all__ = [
    "STAGING",
    "HDF5Shards",
    "check_dataset_folder",
    "commit_environments",
    "default_env_name",
    "env_folder_own",
    "export_dataset",
    "export_environment",
    "export_hdf5",
    "file_sha256",
    "is_dataset",
    "load_manifest",
    "new_manifest",
    "open_dataset",
    "plan_environment",
    "recover_dataset",
    "write_manifest",
]
