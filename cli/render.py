"""``ipmap render``: a map (or a dataset environment) as a PNG."""

from __future__ import annotations

from pathlib import Path

import click

from cli.common import handle_errors
from ipmap.costmap import CostMap
from ipmap.render import render_esdf3d_slices, render_layer, render_panel, write_png


@click.command("render")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="PNG file.")
@click.option("--layer", type=click.Choice(["cost", "esdf", "occupancy", "height", "all",
                                            "esdf3d"]),
              default="cost", show_default=True, help="Layer to draw (all = labelled panel).")
@click.option("--trajectory", is_flag=True, help="Draw the camera trajectory.")
@click.option("--max-px", type=int, default=1400, show_default=True, help="Largest image side.")
@handle_errors
def render_cmd(path: Path, output: Path, layer: str, trajectory: bool, max_px: int):
    """Render the map in PATH (a map directory or map.h5) top-down, north up."""
    cm = CostMap.load(path)
    traj = cm.trajectory_xyz if trajectory else None
    pairs = None
    if layer == "all":
        img = render_panel(cm, traj, pairs)
    elif layer == "esdf3d":
        img = render_esdf3d_slices(cm)
    else:
        img = render_layer(cm, layer, traj, pairs, max_px=max_px)
    write_png(output, img)
    click.echo(f"wrote {output} ({img.shape[1]}x{img.shape[0]})")
