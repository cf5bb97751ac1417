"""Later pipeline stages the demo runs on the synthetic scene."""

from __future__ import annotations

from pathlib import Path

from cli.common import echo_summary, progress
from ipmap.config import ExportConfig
from ipmap.dataset import export_dataset, validate
from ipmap.dataset.render import environment_overlay
from ipmap.pipeline import build_map
from ipmap.render import render_layer, write_png


def run_later_stages(output: Path, scene_dir: Path) -> None:
    summary = build_map(scene_dir, output / "map", iplanner_out=output / "iplanner_env",
                        progress_factory=progress)
    summary.pop("fusion", None)
    echo_summary(f"cost map: {output / 'map'} (preview.png shows every layer); "
                 f"iPlanner TrainingData folder: {output / 'iplanner_env'}", summary)
    dataset = output / "dataset"
    summary = export_dataset(scene_dir, output / "map", dataset,
                             cfg=ExportConfig(env_name="garage", overwrite=True),
                             progress_factory=progress)
    problems, _ = validate(dataset)
    summary["validate"] = "ok" if not problems else "; ".join(problems)
    cm, traj, pairs = environment_overlay(dataset, "garage")
    write_png(output / "dataset_garage.png", render_layer(cm, "cost", traj, pairs))
    echo_summary(f"training set: {dataset} (start/goal pairs drawn in "
                 f"{output / 'dataset_garage.png'})", summary)
