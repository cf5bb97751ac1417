"""Later pipeline stages the demo runs on the synthetic scene."""

from __future__ import annotations

from pathlib import Path

from cli.common import echo_summary, progress
from ipmap.pipeline import build_map


def run_later_stages(output: Path, scene_dir: Path) -> None:
    summary = build_map(scene_dir, output / "map", iplanner_out=output / "iplanner_env",
                        progress_factory=progress)
    summary.pop("fusion", None)
    echo_summary(f"cost map: {output / 'map'} (preview.png shows every layer); "
                 f"iPlanner TrainingData folder: {output / 'iplanner_env'}", summary)
