"""Describers of ipmap's own outputs (maps); None when the path is not one."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def describe_dataset(root: Path) -> dict:
    from ipmap.dataset.schema import read_manifest

    m = read_manifest(root)
    envs = m["environments"]
    sizes = [s["bytes"] for e in envs for s in e["shards"]]
    return {
        "kind": "ipmap dataset",
        "path": str(root),
        "made_by": f"ipmap {m.get('ipmap_version')} (schema {m.get('schema_version')})",
        "environments": {e["name"]: f"{e['frames']} frames, {e['samples']['train']} train / "
                                    f"{e['samples']['val']} val samples, "
                                    f"{e['image_size'][0]}x{e['image_size'][1]}, "
                                    f"{len(e['shards'])} shards, {e['goals']} goals"
                         for e in envs},
        "frames": sum(e["frames"] for e in envs),
        "samples_train": sum(e["samples"]["train"] for e in envs),
        "samples_val": sum(e["samples"]["val"] for e in envs),
        "image_sizes": sorted({f"{e['image_size'][0]}x{e['image_size'][1]}" for e in envs}),
        "shards": len(sizes),
        "shard_mb": ({"min": round(min(sizes) / 1e6, 2), "max": round(max(sizes) / 1e6, 2),
                      "total": round(sum(sizes) / 1e6, 2)} if sizes else {}),
    }


def describe(path: Path) -> dict | None:
    path = Path(path)
    if path.is_dir() and (path / "manifest.json").is_file():
        return describe_dataset(path)
    map_file = path / "map.h5" if path.is_dir() else path
    if map_file.suffix == ".h5" and map_file.is_file():
        from ipmap.costmap import OBSTACLE, UNKNOWN, CostMap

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
            "cost_range": [float(np.nanmin(cm.layers["cost"])),
                           float(np.nanmax(cm.layers["cost"]))] if "cost" in cm.layers else None,
            "obstacle_fraction": round(float((occ == OBSTACLE).mean()), 4) if occ is not None
            else None,
            "unknown_fraction": round(float((occ == UNKNOWN).mean()), 4) if occ is not None
            else None,
            "cost_model": cm.setting("cost", "model"),
            "terrain": cm.setting("terrain", "mode"),
            "esdf_3d": None if cm.esdf3d is None else f"{cm.esdf3d.shape} at {cm.esdf3d_voxel_m} m",
            "source": (cm.metadata.get("source") or {}).get("path"),
        }
        return out
    return None
