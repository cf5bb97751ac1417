"""``ipmap demo``: build the synthetic scene and run every pipeline stage on it."""

from __future__ import annotations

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
@click.option("--frames", type=int, default=300, show_default=True, help="Frames to render.")
@click.option("--seed", type=int, default=0, show_default=True, help="Scene seed.")
@click.option("--ramp", is_flag=True, help="Sloped-ground variant of the scene.")
@handle_errors
def demo_cmd(output: Path, frames: int, seed: int, ramp: bool):
    """Render a synthetic garage (known geometry) and run the pipeline on it."""
    from ipmap.config import FusionConfig
    from ipmap.pipeline import fuse_source
    from ipmap.sim.synth import write_demo_scene

    t0 = time.perf_counter()
    scene_dir = output / "scene"
    bar = progress(frames, "render")
    write_demo_scene(scene_dir, seed=seed, n_frames=frames, ramp=ramp, progress=bar)
    bar.close()
    click.echo(f"scene: {frames} frames (iPlanner CollectedData layout) in {scene_dir}")
    result, _ = fuse_source(
        scene_dir, output / "cloud.ply", fus_cfg=FusionConfig(), progress_factory=progress
    )
    echo_summary(f"fused cloud: {output / 'cloud.ply'}", result.summary())
    from . import demo_stages

    demo_stages.run_later_stages(output, scene_dir)
    click.echo(f"demo done in {time.perf_counter() - t0:.1f} s; outputs in {output}")
