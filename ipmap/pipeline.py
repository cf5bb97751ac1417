"""End-to-end steps shared by the CLI and the Python API."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path

# Every map build ends by writing map.h5. Imported here, with the other map-stage libraries,
# rather than in CostMap.save: at the end of a build it held the GIL for 0.035 s while the
# preview was drawn on the other thread (the end of a 300-frame build 0.02-0.03 s shorter).
import h5py  # noqa: F401

from ipmap import __version__, _native
from ipmap.atomic import (
    LOCK_FILE,
    OWNER_FILE,
    DirLock,
    add_owned,
    check_replaceable,
    holds_something,
    leftover_of,
    read_owner,
    remove_tree,
    replacing,
)
from ipmap.cache import content_key
from ipmap.config import FusionConfig, SourceConfig, apply_overrides, to_dict
from ipmap.errors import ConfigError, InputError, setting
from ipmap.formats.iplanner_text import write_text_atomic
from ipmap.formats.ply import read_ply, write_ply
from ipmap.frames import Sequence
from ipmap.fusion.cloud import cloud_stamp, fuse_source, write_cloud
from ipmap.inspect.render import render_panel, write_png
from ipmap.maps.build import MapConfig, build_cost_map
from ipmap.maps.cost_models import CostConfig
from ipmap.maps.terrain import TerrainConfig
from ipmap.registry import COST_MODELS
from ipmap.sources import open_source


def _fingerprint(seq_desc: dict, src_cfg: SourceConfig, fus_cfg: FusionConfig) -> str:
    return content_key(
        {"source": seq_desc, "source_config": to_dict(src_cfg), "fusion_config": to_dict(fus_cfg)}
    )


def source_fingerprint_desc(seq: Sequence) -> dict:
    """What identifies a source's content cheaply: path, frame list, poses, file stamps."""

    h = hashlib.sha256()
    h.update(seq.T_world_cam.tobytes())
    h.update(seq.source_indices.tobytes())
    p = Path(seq.path)
    stamp = p.stat().st_mtime_ns if p.exists() else 0
    return {
        "path": str(p.resolve()),
        "frames": len(seq),
        "poses_sha256": h.hexdigest(),
        "mtime_ns": stamp,
        "camera": seq.describe()["camera"],
    }


def default_fusion_config(map_cfg) -> FusionConfig:
    """Fusion for a cost map: the voxel its cost model asks for at the map's resolution
    (:meth:`ipmap.registry.CostModel.fusion_voxel_m`: the resolution, or 0.9 x it for the
    iplanner cost model, as iPlanner fuses its cloud at 0.9 x its map voxel)."""
    model = COST_MODELS.get(map_cfg.cost.model)
    return FusionConfig(voxel_size_m=round(model.fusion_voxel_m(map_cfg.cost.resolution_m), 6))


#: Short names (the command-line options) -> (section, field) of the map settings.
MAP_SHORTHANDS = {
    "resolution": ("cost", "resolution_m"),
    "robot_radius": ("cost", "robot_radius_m"),
    "clear_distance": ("cost", "clear_distance_m"),
    "cost_model": ("cost", "model"),
    "robot_height": ("terrain", "robot_height_m"),
    "obstacle_height": ("terrain", "obstacle_height_m"),
    "max_step": ("terrain", "max_step_m"),
    "max_slope": ("terrain", "max_slope_rad"),
    "terrain": ("terrain", "mode"),
    "voxel_size": ("fusion", "voxel_size_m"),
    "min_depth": ("fusion", "min_depth_m"),
    "max_depth": ("fusion", "max_depth_m"),
}
MAP_SECTIONS = ("terrain", "cost", "fusion", "map")


def map_sections(data: dict, origin: str) -> tuple[dict[str, dict], dict]:
    """Sort map settings into sections: ``terrain:``, ``cost:``, ``fusion:`` mappings,
    MapConfig's own fields (``esdf_3d``, ...) and the short names of :data:`MAP_SHORTHANDS`
    (``resolution: 0.1``, ``terrain: absolute``). Returns (sections, keys left over)."""

    own = {f.name for f in dataclasses.fields(MapConfig)} - {"terrain", "cost"}
    sections: dict[str, dict] = {name: {} for name in MAP_SECTIONS}
    said: dict[tuple[str, str], str] = {}  # (section, field) -> the key that set it

    def put(section: str, name: str, value: object, key: str) -> None:
        if (section, name) in said:  # which one wins would be a silent surprise
            raise ConfigError(
                f"{origin}: {said[section, name]!r} and {key!r} both set {section}.{name}"
            )
        said[section, name] = key
        sections[section][name] = value

    rest = {}
    for key, value in data.items():
        if key in ("terrain", "cost", "fusion") and (isinstance(value, dict) or value is None):
            for name, v in (value or {}).items():
                put(key, str(name), v, f"{key}: {name}")
        elif key == "map" and isinstance(value, dict):
            for name, v in value.items():
                put("map", str(name), v, f"map: {name}")
        elif key in MAP_SHORTHANDS:
            section, name = MAP_SHORTHANDS[key]
            put(section, name, value, key)
        elif key in own:
            put("map", key, value, key)
        elif key in ("cost", "fusion", "map"):
            raise ConfigError(f"{origin}: {key!r} must be a mapping of settings")
        else:
            rest[key] = value
    return sections, rest


def map_configs(sections: dict[str, dict], origin: str):
    """(MapConfig, FusionConfig or None) from :func:`map_sections`' sections. Fusion stays
    None (build_map's default, which follows the resolution) unless a setting is given."""

    terrain = apply_overrides(TerrainConfig(), sections.get("terrain") or {}, f"{origin}: terrain")
    cost = apply_overrides(CostConfig(), sections.get("cost") or {}, f"{origin}: cost")
    cfg = apply_overrides(MapConfig(terrain=terrain, cost=cost), sections.get("map") or {}, origin)
    fus = None
    if sections.get("fusion"):
        fus = apply_overrides(default_fusion_config(cfg), sections["fusion"], f"{origin}: fusion")
        fus.validate(f"{origin}: fusion")
    return cfg, fus


MAP_FILES = ("map.h5", "cloud.ply", "cloud.ply.json", "preview.png")


def _cached_cloud(cloud: Path, side: Path, fingerprint: str) -> bool:
    """Whether ``cloud`` is the fusion of this source and config: its sidecar must carry the
    fingerprint and the cloud file's own size and checksum, so a cloud copied, fused from
    another source or renamed in by a run killed before its sidecar is never taken for it."""
    if not (cloud.is_file() and side.is_file()):
        return False
    try:
        meta = json.loads(side.read_text())
        if not isinstance(meta, dict) or meta.get("fingerprint") != fingerprint:
            return False
        if meta.get("cloud_bytes") != cloud.stat().st_size:
            return False
        return meta.get("cloud_sha256") == cloud_stamp(cloud)["cloud_sha256"]
    except (OSError, ValueError):
        return False


def check_map_folder(out_dir: Path) -> None:
    """A map is written into a new or empty folder or a map folder ipmap made: one whose
    owner record is a map's and lists every map file now in it. Never into another folder,
    where ``map.h5`` or ``cloud.ply`` could be the user's, nor into a dataset or another
    ipmap tool's folder."""

    out_dir = Path(out_dir)
    if not holds_something(out_dir) or not _entries_besides_leftovers(out_dir):
        return
    record = read_owner(out_dir)
    if record is not None and record.get("kind") != "map":
        raise InputError(
            f"{out_dir}: exists and is not an ipmap map folder (it is an ipmap "
            f"{record.get('kind')} folder); choose a new or empty folder"
        )
    listed = record.get("files") if record is not None else None
    listed = set(listed) if isinstance(listed, list) else set()
    mine = [
        n
        for n in MAP_FILES
        if ((out_dir / n).exists() or (out_dir / n).is_symlink()) and n not in listed
    ]
    if record is None or mine:
        what = f" ({mine[0]!r} is not ipmap's)" if record is not None else ""
        raise InputError(
            f"{out_dir}: exists and is not an ipmap map folder{what}; choose a new or empty folder"
        )


def _leftover(p: Path) -> bool:
    """A temporary file ipmap writes a map file or the owner record under (a killed run's)."""
    info = leftover_of(p.name)
    return info is not None and info[0] in (*MAP_FILES, OWNER_FILE) and not p.is_symlink()


def _entries_besides_leftovers(out_dir: Path) -> bool:
    return any(p.name != LOCK_FILE and not _leftover(p) for p in out_dir.iterdir())


def _remove_leftovers(out_dir: Path) -> None:
    """Delete what killed runs left half-written (the caller holds the folder's lock)."""
    for p in out_dir.iterdir():
        if _leftover(p):
            remove_tree(p)


def _remove_own_files(out_dir: Path) -> None:
    """Undo a failed build in a folder it created: its map files, owner record and
    temporary files (this process's), nothing else."""

    for p in out_dir.iterdir():
        info = leftover_of(p.name)
        if p.name in (*MAP_FILES, OWNER_FILE) or (info is not None and info[2] == os.getpid()):
            remove_tree(p)


def _nested(a: Path, b: Path) -> bool:
    a, b = Path(a).resolve(), Path(b).resolve()
    return a == b or a in b.parents or b in a.parents


def build_map(
    source,
    out_dir: Path,
    src_cfg: SourceConfig | None = None,
    fus_cfg: FusionConfig | None = None,
    map_cfg=None,
    iplanner_out: Path | None = None,
    name: str = "tsdf1",
    progress_factory=None,
    overwrite: bool = False,
) -> dict:
    """SOURCE (anything ``fuse`` reads, or a .ply) -> MAP_DIR with map.h5, cloud.ply,
    preview.png (and optionally an iPlanner TrainingData folder, replaced only with
    ``overwrite`` and only when ipmap wrote all of it). Returns a summary.

    An existing ``cloud.ply`` fused from the same source with the same source and fusion
    config is reused, so changing only cost parameters does not re-fuse.
    """

    t0 = time.perf_counter()
    src_cfg = src_cfg or SourceConfig()
    map_cfg = map_cfg or MapConfig()
    # Every setting before any fusion work, not after (a bad cost model is refused here,
    # not once terrain has run).
    map_cfg.validate()
    src_cfg.validate()
    if fus_cfg is not None:
        fus_cfg.validate()
    _native.check_kernels()  # IPMAP_KERNELS, before any fusion work
    out_dir = Path(out_dir)
    check_map_folder(out_dir)
    if iplanner_out is not None:
        if _nested(out_dir, iplanner_out):
            raise ConfigError(
                f"{setting('iplanner_out', str(iplanner_out))}: must be a folder "
                f"of its own, outside the map folder {out_dir}"
            )
        check_replaceable(iplanner_out, overwrite)
    created = not out_dir.exists()
    # One writer at a time: two runs into one folder would mix their map and cloud.
    with DirLock(out_dir, "map folder"):
        check_map_folder(out_dir)  # again, now that no other run can change it
        _remove_leftovers(out_dir)
        # The folder is claimed before any map file is in it: a run killed part-way (kill -9,
        # a power cut: no clean-up) leaves a map folder the next run takes over, not one that
        # holds a cloud and no record of whose it is.
        add_owned(out_dir, "map", list(MAP_FILES))
        try:
            return _build_map_locked(
                source, out_dir, src_cfg, fus_cfg, map_cfg, iplanner_out, name, progress_factory, t0
            )
        except BaseException:
            if created:  # leave no half-built map (and no unowned files) behind
                _remove_own_files(out_dir)
            raise


def _build_map_locked(
    source,
    out_dir: Path,
    src_cfg: SourceConfig,
    fus_cfg,
    map_cfg,
    iplanner_out,
    name: str,
    progress_factory,
    t0: float,
) -> dict:
    # Leaving the stack (also on an error) waits for the background writes, then completes
    # (or removes) the TrainingData folder.
    with ExitStack() as stack:
        background = stack.enter_context(ThreadPoolExecutor(1))
        return _build_map_steps(
            stack,
            background,
            source,
            out_dir,
            src_cfg,
            fus_cfg,
            map_cfg,
            iplanner_out,
            name,
            progress_factory,
            t0,
        )


def _build_map_steps(
    stack,
    background,
    source,
    out_dir: Path,
    src_cfg: SourceConfig,
    fus_cfg,
    map_cfg,
    iplanner_out,
    name: str,
    progress_factory,
    t0: float,
) -> dict:
    import numpy as np

    cloud_path = out_dir / "cloud.ply"
    side = cloud_path.with_suffix(".ply.json")
    seq = cloud_job = None
    base_heights = traj = None
    fusion_summary: dict = {"reused": False}
    srcs = source if isinstance(source, list | tuple) else [source]
    if len(srcs) == 1 and Path(srcs[0]).suffix.lower() == ".ply":
        if iplanner_out is not None:
            raise ConfigError(
                f"{setting('iplanner_out')} needs the frames: give a source, not a .ply"
            )
        if src_cfg is not None:
            import dataclasses

            set_fields = [
                f.name
                for f in dataclasses.fields(src_cfg)
                if getattr(src_cfg, f.name) != getattr(SourceConfig(), f.name)
            ]
            if set_fields:
                raise ConfigError(
                    f"{srcs[0]}: source settings ({', '.join(set_fields)}) do "
                    f"not apply to an already fused .ply"
                )
        points = read_ply(srcs[0])
        fusion_summary = {"input_cloud": str(srcs[0]), "points": int(len(points))}
        source_desc = {"kind": "ply", "path": str(srcs[0])}
        import shutil

        out_dir.mkdir(parents=True, exist_ok=True)
        if Path(srcs[0]).resolve() != cloud_path.resolve():
            with replacing(cloud_path) as tmp:
                shutil.copyfile(srcs[0], tmp)
        # No fingerprint: this cloud is never reused for a recording.
        write_text_atomic(
            side,
            json.dumps(
                {"ipmap_version": __version__, "source": source_desc, **cloud_stamp(cloud_path)},
                indent=1,
            ),
        )
    else:
        if fus_cfg is None:
            fus_cfg = default_fusion_config(map_cfg)
        seq = open_source(source, src_cfg)
        source_desc = seq.describe()
        fp = _fingerprint(source_fingerprint_desc(seq), src_cfg, fus_cfg)
        out_dir.mkdir(parents=True, exist_ok=True)
        if _cached_cloud(cloud_path, side, fp):
            points = read_ply(cloud_path)
            fusion_summary = {"reused": True, "points": int(len(points))}
        else:
            result, _ = fuse_source(source, None, src_cfg, fus_cfg, progress_factory, seq=seq)
            # the map needs only the points: 20 MB less for the map stage's arrays
            result.counts = result.voxel_coords = None
            if len(result.points) == 0:
                write_ply(cloud_path, result.points)  # its error: nothing to write
            # written (and checksummed) by a second thread while the map is built
            cloud_job = background.submit(
                write_cloud, cloud_path, result, seq, src_cfg, fus_cfg, fp
            )
            points = result.points
            fusion_summary = {"reused": False, **result.summary()}
        traj = seq.T_world_cam[:, :3, 3]
        if seq.T_world_base is not None:
            base_heights = seq.T_world_base[:, 2, 3]
    writer = None
    if iplanner_out is not None:
        from ipmap.formats.iplanner_text import TrainingFolderWriter

        assert seq is not None  # a .ply source was refused above
        # its frames (depth files, poses) are written while the map is built
        bar = progress_factory(len(seq), "iplanner folder") if progress_factory else None
        if bar is not None:
            stack.callback(bar.close)
        writer = stack.enter_context(TrainingFolderWriter(Path(iplanner_out), seq, name, bar))
        writer.format_cloud(points)
    cm, summary = build_cost_map(
        points,
        map_cfg,
        base_heights=base_heights,
        trajectory_xyz=traj,
        metadata={
            "source": source_desc,
            "source_config": to_dict(src_cfg),
            "fusion_config": to_dict(fus_cfg) if fus_cfg else None,
        },
    )
    if writer is not None:  # the text maps, while this thread writes map.h5 and the preview
        # the map cloud: the points on the map's known cells (found in the writer's thread)
        writer.start_maps(
            cm, keep=lambda: np.isin(cm.lookup("occupancy", points[:, :2], outside=-1), (0, 1))
        )
    if cloud_job is not None:  # done by now; its errors come first, as they always did
        cloud_job.result()
    # the preview is drawn on the second thread while this one writes map.h5
    preview = background.submit(
        lambda: write_png(out_dir / "preview.png", render_panel(cm, trajectory=traj))
    )
    cm.save(out_dir / "map.h5")
    preview.result()
    if writer is not None:
        writer.finish(points, map_cfg.cost.clear_distance_m, cloud_file=cloud_path)
    notes = {"source_notes": seq.notes} if seq is not None else {}
    return {
        "map": str(out_dir / "map.h5"),
        "fusion": fusion_summary,
        **summary,
        **notes,
        "seconds": round(time.perf_counter() - t0, 3),
    }
