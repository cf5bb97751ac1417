"""``ipmap demo``: build the synthetic scene and run every pipeline stage on it."""

from __future__ import annotations

import re
import time
from pathlib import Path

import click

from .common import echo_summary, handle_errors, progress


@click.command("demo", short_help="Synthetic garage through every pipeline stage.")
@click.option(
    "-o",
    "--output",
    type=click.Path(path_type=Path),
    default=Path("demo_out"),
    show_default=True,
    help="Output folder.",
)
@click.option(
    "--frames",
    type=click.IntRange(1, 100_000),
    default=300,
    show_default=True,
    help="Frames to render.",
)
@click.option(
    "--seed", type=click.IntRange(0, 2**32 - 1), default=0, show_default=True, help="Scene seed."
)
@click.option("--ramp", is_flag=True, help="Sloped-ground variant of the scene.")
@handle_errors
def demo_cmd(output: Path, frames: int, seed: int, ramp: bool):
    """Render a synthetic garage (known geometry) and run the pipeline on it."""
    from ipmap.atomic import check_replaceable, remove_tree
    from ipmap.config import FusionConfig
    from ipmap.pipeline import fuse_source
    from ipmap.sim.synth import write_demo_scene

    t0 = time.perf_counter()
    scene_dir = output / "scene"
    # A second demo run replaces the first; a folder holding anything else is refused.
    check_replaceable(output, overwrite=True, own=_demo_wrote)
    remove_tree(scene_dir)  # all of it the demo's (checked): no frames of a longer earlier run
    bar = progress(frames, "render")
    write_demo_scene(scene_dir, seed=seed, n_frames=frames, ramp=ramp, progress=bar)
    bar.close()
    click.echo(f"scene: {frames} frames (iPlanner CollectedData layout) in {scene_dir}")
    result, _ = fuse_source(
        scene_dir, output / "cloud.ply", fus_cfg=FusionConfig(), progress_factory=progress
    )
    echo_summary(f"fused cloud: {output / 'cloud.ply'}", result.summary())
    _later_stages(output, scene_dir)
    click.echo(f"demo done in {time.perf_counter() - t0:.1f} s; outputs in {output}")


#: What the demo writes into its folder: the later stages' outputs check their own contents
#: when they replace them; the scene's files are listed here.
_DEMO_OUTPUTS = (
    "cloud.ply",
    "cloud.ply.json",
    "map",
    "iplanner_env",
    "dataset",
    "dataset_garage.png",
    "dataset_costmap",
)
_SCENE_FILES = (
    "",
    "depth",
    "camera_extrinsic.txt",
    "depth_intrinsic.txt",
    "odom_ground_truth.txt",
    "scene.json",
)


def _demo_wrote(rel: str) -> bool:
    top, _, rest = rel.partition("/")
    if top in _DEMO_OUTPUTS:
        return True
    return top == "scene" and (
        rest in _SCENE_FILES or re.fullmatch(r"depth/\d+\.png", rest) is not None
    )


def _later_stages(output: Path, scene_dir: Path) -> None:
    """The cost map, two training sets and their pictures, from the rendered scene."""
    from ipmap.config import ExportConfig
    from ipmap.dataset import export_dataset, validate
    from ipmap.dataset.render import environment_overlay
    from ipmap.inspect.render import render_layer, write_png
    from ipmap.pipeline import build_map

    # The second training set: goals drawn on the cost map 2-8 m ahead within 45 degrees of
    # the heading (many behind obstacles), depth stored small so that training on a CPU is
    # quick.
    train_export = ExportConfig(
        env_name="garage",
        goals="costmap",
        goal_distance_m=(2.0, 8.0),
        image_size=(96, 160),
        overwrite=True,
    )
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
        scene_dir, output / "map", train_set, cfg=train_export, progress_factory=progress
    )
    problems, _ = validate(train_set)
    summary["validate"] = "ok" if not problems else "; ".join(problems)
    echo_summary(
        f"training set with goals sampled on the map, for ipmap train: {train_set}", summary
    )
