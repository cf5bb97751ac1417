"""``ipmap render``: a map (or a dataset environment) as a PNG."""

from __future__ import annotations

from pathlib import Path

import click

from .common import handle_errors, png_output

# The layer names of ipmap.inspect.render.LAYERS, written out so that `ipmap --help` need not import
# OpenCV; tests/inspect/test_render.py checks that the two agree.
LAYER_CHOICES = ("cost", "esdf", "occupancy", "height", "slope", "step", "traversable")


@click.command("render", short_help="A map or dataset environment as a PNG.")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="PNG file.")
@click.option(
    "--layer",
    type=click.Choice([*LAYER_CHOICES, "all", "esdf3d"]),
    default="cost",
    show_default=True,
    help="Layer to draw (all = labelled panel).",
)
@click.option("--trajectory", is_flag=True, help="Draw the camera trajectory.")
@click.option(
    "--max-px",
    type=click.IntRange(64, 20000),
    default=1400,
    show_default=True,
    help="Largest side of the map area, pixels (single layers; the title, ticks and "
    "colour bar are added around it; small maps are enlarged to 500 px).",
)
@click.option(
    "--env",
    "env_name",
    help="Dataset: the environment to draw (with its trajectory and a sample of start/goal pairs).",
)
@click.option(
    "--pairs",
    "n_pairs",
    type=click.IntRange(min=0),
    default=40,
    show_default=True,
    help="Dataset: how many start/goal pairs to draw.",
)
@handle_errors
def render_cmd(
    path: Path,
    output: Path,
    layer: str,
    trajectory: bool,
    max_px: int,
    env_name: str | None,
    n_pairs: int,
):
    """Render the map in PATH (a map directory, map.h5, or a dataset with --env) top-down,
    north up."""
    from ipmap.inspect.render import render_esdf3d_slices, render_layer, render_panel, write_png
    from ipmap.maps.costmap import CostMap

    png_output(output)
    pairs = None
    if (path / "manifest.json").is_file():
        from ipmap.dataset.render import environment_overlay

        cm, traj, pairs = environment_overlay(path, env_name, n_pairs)
    else:
        if env_name:
            raise click.UsageError("--env is for dataset directories")
        cm = CostMap.load(path)
        traj = cm.trajectory_xyz if trajectory else None
    if layer == "all":
        img = render_panel(cm, traj, pairs)
    elif layer == "esdf3d":
        img = render_esdf3d_slices(cm)
    else:
        img = render_layer(cm, layer, traj, pairs, max_px=max_px)
    write_png(output, img)
    click.echo(f"wrote {output} ({img.shape[1]}x{img.shape[0]})")
