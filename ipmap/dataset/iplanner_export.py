"""Export format ``iplanner``: iPlanner TrainingData folders and a training list (not the
``iplanner`` source type, which reads such folders, nor the cost model or goal mode)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ipmap.atomic import DirLock, check_replaceable
from ipmap.config import ExportConfig, SourceConfig
from ipmap.errors import InputError
from ipmap.formats.iplanner_text import write_text_atomic, write_training_folder
from ipmap.formats.ply import read_ply
from ipmap.maps.costmap import FREE, OBSTACLE, CostMap
from ipmap.registry import EXPORT_FORMATS
from ipmap.sources import open_source

TRAINING_LIST = "training_list.txt"


def export_training_folder(
    source,
    map_dir: Path,
    cm: CostMap,
    out_dir: Path,
    name: str,
    src_cfg: SourceConfig,
    cfg: ExportConfig,
    progress_factory=None,
) -> dict:
    """Write ``out_dir/<name>/`` as an iPlanner TrainingData environment (depth, poses,
    intrinsics, cloud.ply, maps/) and list it in ``out_dir/training_list.txt``."""

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    env = out_dir / name
    check_replaceable(env, cfg.overwrite)
    cloud_file = Path(map_dir) / "cloud.ply"
    if not cloud_file.is_file():
        raise InputError(f"{map_dir}: no cloud.ply next to the map (build it with build-cost-map)")
    seq = open_source(source, src_cfg)
    points = read_ply(cloud_file)
    map_points = points[
        np.isin(cm.lookup("occupancy", points[:, :2], outside=-1), (FREE, OBSTACLE))
    ]
    clear = float(cm.setting("cost", "clear_distance_m", 1.0))
    listing = out_dir / TRAINING_LIST
    with DirLock(out_dir, "dataset"):  # one writer of the training list at a time
        check_replaceable(env, cfg.overwrite)
        bar = progress_factory(len(seq), f"iplanner {name}") if progress_factory else None
        try:
            write_training_folder(
                env, seq, cm, points, map_points, "tsdf1", clear, bar, cloud_file=cloud_file
            )
        finally:
            if bar is not None:
                bar.close()
        names = listing.read_text().split() if listing.is_file() else []
        if name not in names:
            names.append(name)
        write_text_atomic(listing, "".join(f"{n}\n" for n in names))
    return {
        "dataset": str(out_dir),
        "environment": name,
        "format": "iplanner",
        "frames": len(seq),
        "training_list": str(listing),
        "dropped": dict(seq.dropped),
        "seconds": round(time.perf_counter() - t0, 3),
    }


class IPlannerTrainingFolders:
    """Export format ``iplanner``: one iPlanner TrainingData folder per environment, listed
    in ``training_list.txt`` (iPlanner's own loader reads it)."""

    name = "iplanner"
    description = "iPlanner TrainingData folders and training_list.txt"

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
        # frame_hook is for the hdf5 format's shard writer; these folders are written whole
        return export_training_folder(
            source, map_dir, CostMap.load(map_dir), out_dir, name, src_cfg, cfg, progress_factory
        )


EXPORT_FORMATS.register(IPlannerTrainingFolders())

__all__ = ["TRAINING_LIST", "IPlannerTrainingFolders", "export_training_folder"]
