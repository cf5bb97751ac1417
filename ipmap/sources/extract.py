"""Any source -> an iPlanner CollectedData environment folder (so bags can feed iPlanner)."""

from __future__ import annotations

import json
import time
from pathlib import Path

from ipmap import __version__
from ipmap.config import SourceConfig, to_dict
from ipmap.formats.iplanner_text import AtomicFolder, write_frames
from ipmap.sources import open_source
from ipmap.sources.iplanner import TIMESTAMPS


def extract(
    source,
    out_dir: Path,
    cfg: SourceConfig | None = None,
    overwrite: bool = False,
    progress_factory=None,
) -> dict:
    """Write the synchronised frames of ``source`` to ``out_dir`` as iPlanner CollectedData
    (``depth/``, ``odom_ground_truth.txt``, ``camera_extrinsic.txt``, ``depth_intrinsic.txt``)
    plus ``timestamps.txt`` and ``ipmap_source.json`` (config, version, what was dropped)."""
    t0 = time.perf_counter()
    cfg = cfg or SourceConfig()
    out_dir = Path(out_dir)
    with AtomicFolder(out_dir, overwrite=overwrite) as tmp:
        seq = open_source(source, cfg)
        bar = progress_factory(len(seq), "extract") if progress_factory else None
        try:
            written = write_frames(tmp, seq, bar)
        finally:
            if bar is not None:
                bar.close()
        # Plain numbers (repr of a Python float: shortest exact form), one per frame.
        (tmp / TIMESTAMPS).write_text("".join(f"{float(t)!r}\n" for t in seq.timestamps_s))
        summary = {
            "output": str(out_dir),
            "frames": len(seq),
            "dropped": dict(seq.dropped),
            "poses": written["base_poses"],
            "camera": seq.camera.describe(),
            "trajectory_m": round(seq.trajectory_length_m(), 3),
            "source_notes": list(seq.notes),
            "seconds": round(time.perf_counter() - t0, 3),
        }
        meta = {
            "ipmap_version": __version__,
            "source": seq.describe(),
            "source_config": to_dict(cfg),
            "summary": summary,
        }
        (tmp / "ipmap_source.json").write_text(json.dumps(meta, indent=1))
    return summary


__all__ = ["extract"]
