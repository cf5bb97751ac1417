"""Later pipeline stages the demo runs on the synthetic scene."""

from __future__ import annotations

from pathlib import Path

from ipmap.config import ExportConfig
from ipmap.dataset import export_dataset, validate
from ipmap.dataset.render import environment_overlay
from ipmap.inspect.render import render_layer, write_png
from ipmap.pipeline import build_map

from .common import echo_summary, progress

#: The demo's second training set: goals drawn on the cost map 2-8 m ahead within 45 degrees
#: of the heading (many behind obstacles), depth stored small so that training on a CPU is quick.
TRAIN_EXPORT = ExportConfig(
    env_name="garage",
    goals="costmap",
    goal_distance_m=(2.0, 8.0),
    image_size=(96, 160),
    overwrite=True,
)


def run_later_stages(output: Path, scene_dir: Path) -> None:
    # The demo's folders are its own: a second run replaces them (only what ipmap wrote).
    summary = build_map(
        scene_dir,
        output / "map",
        iplanner_out=output / "iplanner_env",
        progress_factory=progress,
        overwrite=True,
    )
    summary.pop("fusion", None)
    echo_summary(
        f"cost map: {output / 'map'} (preview.png shows every layer); "
        f"iPlanner TrainingData folder: {output / 'iplanner_env'}",
        summary,
    )
    dataset = output / "dataset"
    summary = export_dataset(
        scene_dir,
        output / "map",
        dataset,
        cfg=ExportConfig(env_name="garage", overwrite=True),
        progress_factory=progress,
    )
    problems, _ = validate(dataset)
    summary["validate"] = "ok" if not problems else "; ".join(problems)
    cm, traj, pairs = environment_overlay(dataset, "garage")
    write_png(output / "dataset_garage.png", render_layer(cm, "cost", traj, pairs))
    echo_summary(
        f"training set: {dataset} (start/goal pairs drawn in {output / 'dataset_garage.png'})",
        summary,
    )
    # Look-ahead goals lie on the driven path, so their straight lines are already free: a
    # planner learns nothing from them. Goals sampled on the map often lie behind obstacles.
    train_set = output / "dataset_costmap"
    summary = export_dataset(
        scene_dir, output / "map", train_set, cfg=TRAIN_EXPORT, progress_factory=progress
    )
    problems, _ = validate(train_set)
    summary["validate"] = "ok" if not problems else "; ".join(problems)
    echo_summary(
        f"training set with goals sampled on the map, for ipmap train: {train_set}", summary
    )
