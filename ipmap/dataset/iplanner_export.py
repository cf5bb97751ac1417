"""``export-dataset --format iplanner``: iPlanner TrainingData folders and a training list."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ipmap.atomic import DirLock, check_replaceable
from ipmap.config import ExportConfig, SourceConfig
from ipmap.costmap import FREE, OBSTACLE, CostMap
from ipmap.errors import InputError
from ipmap.iplanner_io import write_text_atomic, write_training_folder
from ipmap.sources import open_source

TRAINING_LIST = "training_list.txt"


def export_iplanner(source, map_dir: Path, cm: CostMap, out_dir: Path, name: str,
                    src_cfg: SourceConfig, cfg: ExportConfig, progress_factory=None) -> dict:
    """Write ``out_dir/<name>/`` as an iPlanner TrainingData environment (depth, poses,
    intrinsics, cloud.ply, maps/) and list it in ``out_dir/training_list.txt``."""
    from ipmap.fusion import read_ply

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    env = out_dir / name
    check_replaceable(env, cfg.overwrite)
    cloud_file = Path(map_dir) / "cloud.ply"
    if not cloud_file.is_file():
        raise InputError(f"{map_dir}: no cloud.ply next to the map (build it with "
                         f"build-cost-map)")
    seq = open_source(source, src_cfg)
    points = read_ply(cloud_file)
    map_points = points[np.isin(cm.lookup("occupancy", points[:, :2], outside=-1),
                                (FREE, OBSTACLE))]
    clear = float(cm.setting("cost", "clear_distance_m", 1.0))
    listing = out_dir / TRAINING_LIST
    with DirLock(out_dir, "dataset"):  # one writer of the training list at a time
        check_replaceable(env, cfg.overwrite)
        bar = progress_factory(len(seq), f"iplanner {name}") if progress_factory else None
        try:
            write_training_folder(env, seq, cm, points, map_points, "tsdf1", clear, bar,
                                  cloud_file=cloud_file)
        finally:
            if bar is not None:
                bar.close()
        names = listing.read_text().split() if listing.is_file() else []
        if name not in names:
            names.append(name)
        write_text_atomic(listing, "".join(f"{n}\n" for n in names))
    return {"dataset": str(out_dir), "environment": name, "format": "iplanner",
            "frames": len(seq), "training_list": str(listing), "dropped": dict(seq.dropped),
            "seconds": round(time.perf_counter() - t0, 3)}


__all__ = ["TRAINING_LIST", "export_iplanner"]
