"""``ipmap evaluate``: closed-loop success rate and SPL of a trained planner in a world."""

from __future__ import annotations

from pathlib import Path

import click

from ipmap.config import EvalConfig

from .common import echo_summary, handle_errors, progress
from .options import config_options, make_config


@click.command("evaluate", short_help="A trained planner closed-loop in a world: success, SPL.")
@click.argument("run", type=click.Path(path_type=Path))
@click.option(
    "--world",
    required=True,
    type=click.Path(path_type=Path),
    help="A .ply/.obj mesh, an ipmap.sim.synth scene.json (or its folder), or a JSON box "
    'list {"boxes": [[xmin, ymin, zmin, xmax, ymax, zmax], ...]}.',
)
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(path_type=Path),
    help="Evaluation folder (eval.json, timing.json, episodes.png, episode_*.png).",
)
@config_options(EvalConfig, metavars={"distance_m": "MIN,MAX"})
@click.option(
    "--dataset",
    type=click.Path(path_type=Path),
    help="The run's training dataset, for its camera (default: the one the run names).",
)
@click.option(
    "--device",
    type=click.Choice(["auto", "cpu", "cuda"]),
    default="auto",
    show_default=True,
    help="Torch device for the planner (auto: cuda when present).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def evaluate_cmd(run, world, output, dataset, device, as_json, **kw):
    """Drive RUN's planner closed-loop in WORLD, with the straight line and an oracle on the
    same episodes: success rate, SPL, collisions and timeouts."""
    from ipmap.train import require_torch

    require_torch()
    from ipmap.train.evaluate import evaluate_run

    cfg = make_config(EvalConfig, kw)
    s = evaluate_run(
        run, world, output, cfg, dataset=dataset, device=device, progress_factory=progress
    )
    summary = {"output": s["output"], "episodes": s["episodes"]}
    for name, t in s["totals"].items():
        summary[name] = {
            k: t[k]
            for k in ("success_rate", "spl", "collision_rate", "timeout_rate", "left_floor_rate")
        }
    summary["planning steps per s"] = s["timing"]["planner_steps_per_s"]
    echo_summary(f"evaluated: {output}", summary, as_json)
