"""What a path holds: sources, point clouds, cost maps and datasets (``ipmap info``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ipmap.config import SourceConfig
from ipmap.errors import InputError


def describe_source(path, cfg: SourceConfig | None = None, sample_frames: int = 12) -> dict:
    from ipmap.sources import open_source  # imported here: slow, and maps do not need it

    seq = open_source(path, cfg or SourceConfig())
    cam = seq.camera
    n = len(seq)
    picks: np.ndarray | list[int] = (
        np.unique(np.linspace(0, n - 1, min(sample_frames, n)).round().astype(int)) if n else []
    )
    lo, hi, med, valid_frac = [], [], [], []
    # One pass over the sampled frames (a bag is read sequentially, not seeked per frame).
    for depth in seq.subset(np.asarray(picks, dtype=np.int64)).iter_depth():
        z = cam.depth_to_metres(depth)
        ok = np.isfinite(z)
        valid_frac.append(float(ok.mean()))
        if ok.any():
            v = z[ok]
            lo.append(float(v.min()))
            hi.append(float(v.max()))
            med.append(float(np.median(v)))
    t = seq.timestamps_s
    pos = seq.T_world_cam[:, :3, 3]
    out = {
        "kind": seq.kind,
        "path": seq.path,
        "frames": n,
        "image_size": f"{cam.width}x{cam.height}",
        "intrinsics": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy},
        "depth_scale_m": cam.depth_scale_m,
        "depth_range_m": [round(min(lo), 3), round(max(hi), 3)] if lo else None,
        "median_depth_m": round(float(np.median(med)), 3) if med else None,
        "valid_pixel_fraction": round(float(np.mean(valid_frac)), 3) if valid_frac else None,
        "depth_sampled_frames": len(picks),
        "time_span_s": round(float(t[-1] - t[0]), 3) if n else 0.0,
        "trajectory_length_m": round(seq.trajectory_length_m(), 3),
        "camera_position_min_m": [round(float(v), 3) for v in pos.min(0)] if n else None,
        "camera_position_max_m": [round(float(v), 3) for v in pos.max(0)] if n else None,
        "dropped": dict(seq.dropped),
        "notes": list(seq.notes),
    }
    return out


def describe_ply(path: Path) -> dict:
    from ipmap.formats.ply import read_ply

    pts = read_ply(path)
    out = {
        "kind": "point cloud (PLY)",
        "path": str(path),
        "points": int(len(pts)),
        "bounds_min_m": [round(float(v), 4) for v in pts.min(0)],
        "bounds_max_m": [round(float(v), 4) for v in pts.max(0)],
    }
    side = Path(str(path) + ".json")
    try:
        meta = json.loads(side.read_text()) if side.is_file() else None
    except (OSError, ValueError, RecursionError):
        meta, out["notes"] = None, [f"{side}: unreadable sidecar, ignored"]
    if isinstance(meta, dict) and isinstance(meta.get("source", {}), dict):
        out["made_by"] = f"ipmap {meta.get('ipmap_version')}"
        out["fusion_config"] = meta.get("fusion_config")
        out["source"] = meta.get("source", {}).get("path")
    return out


def describe(path, cfg: SourceConfig | None = None) -> dict:
    """A JSON-friendly description of any path ipmap knows."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.suffix.lower() == ".ply":
        return describe_ply(path)
    found = describe_output(path)
    if found is not None:
        return found
    from ipmap.sources import detect

    detect(path)
    return describe_source(path, cfg)


def describe_dataset(root: Path) -> dict:
    """Environments, samples, image sizes and shard sizes of an ipmap dataset."""
    from ipmap.dataset.schema import read_manifest

    m = read_manifest(root)
    envs = m["environments"]
    sizes = [s["bytes"] for e in envs for s in e["shards"]]
    return {
        "kind": "ipmap dataset",
        "path": str(root),
        "made_by": f"ipmap {m.get('ipmap_version')} (schema {m.get('schema_version')})",
        "environments": {
            e["name"]: f"{e['frames']} frames, {e['samples']['train']} train / "
            f"{e['samples']['val']} val samples, "
            f"{e['image_size'][0]}x{e['image_size'][1]}, "
            f"{len(e['shards'])} shards, {e['goals']} goals"
            for e in envs
        },
        "frames": sum(e["frames"] for e in envs),
        "samples_train": sum(e["samples"]["train"] for e in envs),
        "samples_val": sum(e["samples"]["val"] for e in envs),
        "image_sizes": sorted({f"{e['image_size'][0]}x{e['image_size'][1]}" for e in envs}),
        "shards": len(sizes),
        "shard_mb": (
            {
                "min": round(min(sizes) / 1e6, 2),
                "max": round(max(sizes) / 1e6, 2),
                "total": round(sum(sizes) / 1e6, 2),
            }
            if sizes
            else {}
        ),
    }


def describe_output(path: Path) -> dict | None:
    """A description of a dataset or a cost map ipmap wrote; None when ``path`` is neither."""
    path = Path(path)
    if path.is_dir() and (path / "manifest.json").is_file():
        return describe_dataset(path)
    map_file = path / "map.h5" if path.is_dir() else path
    if map_file.suffix == ".h5" and map_file.is_file():
        from ipmap.maps.costmap import OBSTACLE, UNKNOWN, CostMap

        cm = CostMap.load(map_file)
        occ = cm.layers.get("occupancy")
        out = {
            "kind": "ipmap cost map",
            "path": str(map_file),
            "made_by": f"ipmap {cm.metadata.get('ipmap_version')}",
            "grid_cells": f"{cm.grid.shape[0]} x {cm.grid.shape[1]}",
            "resolution_m": cm.grid.resolution_m,
            "origin_xy_m": [round(float(v), 4) for v in cm.grid.origin_xy],
            "extent_m": [round(v, 3) for v in cm.grid.extent_m],
            "frame": cm.frame,
            "layers": {k: f"{v.dtype} {v.shape}" for k, v in cm.layers.items()},
            "cost_range": [float(np.nanmin(cm.layers["cost"])), float(np.nanmax(cm.layers["cost"]))]
            if "cost" in cm.layers
            else None,
            "obstacle_fraction": round(float((occ == OBSTACLE).mean()), 4)
            if occ is not None
            else None,
            "unknown_fraction": round(float((occ == UNKNOWN).mean()), 4)
            if occ is not None
            else None,
            "cost_model": cm.setting("cost", "model"),
            "terrain": cm.setting("terrain", "mode"),
            "esdf_3d": None if cm.esdf3d is None else f"{cm.esdf3d.shape} at {cm.esdf3d_voxel_m} m",
            "source": (cm.metadata.get("source") or {}).get("path"),
        }
        return out
    return None


__all__ = ["describe", "describe_dataset", "describe_output", "describe_ply", "describe_source"]
