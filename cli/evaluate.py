"""``ipmap evaluate``: closed-loop success rate and SPL of a trained planner in a world."""

from __future__ import annotations

from pathlib import Path

import click

from cli.common import echo_summary, handle_errors, parse_floats, progress


@click.command("evaluate", short_help="A trained planner closed-loop in a world: success, SPL.")
@click.argument("run", type=click.Path(path_type=Path))
@click.option("--world", required=True, type=click.Path(path_type=Path),
              help="A .ply/.obj mesh, an ipmap.synth scene.json (or its folder), or a JSON box "
                   "list {\"boxes\": [[xmin, ymin, zmin, xmax, ymax, zmax], ...]}.")
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path),
              help="Evaluation folder (eval.json, timing.json, episodes.png, episode_*.png).")
@click.option("--episodes", type=click.IntRange(1), default=20, show_default=True,
              help="Start/goal pairs driven by every planner.")
@click.option("--seed", type=int, default=0, show_default=True, help="Episode sampling seed.")
@click.option("--replan-distance", "replan_distance_m", type=float, default=0.5,
              show_default=True, help="Metres driven along each plan before replanning.")
@click.option("--goal-tolerance", "goal_tolerance_m", type=float, default=0.5,
              show_default=True, help="Success within this distance of the goal, metres.")
@click.option("--max-steps", type=int, default=100, show_default=True,
              help="Planning steps before an episode times out.")
@click.option("--distance", default="3,15", show_default=True, metavar="MIN,MAX",
              help="Start-to-goal straight-line distance, metres.")
@click.option("--require-obstacle", is_flag=True,
              help="Only episodes whose straight line to the goal hits an obstacle.")
@click.option("--robot-radius", "robot_radius_m", type=float,
              help="Collision radius, metres (default: the training maps').")
@click.option("--obstacle-height", "obstacle_height_m", type=float,
              help="Obstacles start this high above the floor (default: the training maps').")
@click.option("--robot-height", "robot_height_m", type=float,
              help="Obstacles end this high above the floor (default: the training maps').")
@click.option("--floor-z", "floor_z_m", type=float,
              help="Floor height of a mesh or box world (default: estimated).")
@click.option("--resolution", "resolution_m", type=float, default=0.05, show_default=True,
              help="Free-space grid cell, metres.")
@click.option("--goal-horizon", "goal_horizon_m", type=float, default=8.0, show_default=True,
              help="Give the network the goal at most this far away, along its direction "
                   "(0 = the true goal).")
@click.option("--depth-noise", type=float, default=0.0, show_default=True,
              help="Gaussian depth noise, standard deviation as a fraction of the depth.")
@click.option("--dropout", type=float, default=0.0, show_default=True,
              help="Fraction of depth pixels dropped.")
@click.option("--base-height", "base_height_m", type=float,
              help="Base height above the floor, metres (default: the run's dataset).")
@click.option("--checkpoint", type=click.Choice(["best", "last"]), default="best",
              show_default=True, help="The run's checkpoint to drive with.")
@click.option("--figures", type=int, default=3, show_default=True,
              help="Episodes drawn in detail.")
@click.option("--dataset", type=click.Path(path_type=Path),
              help="The run's training dataset, for its camera (default: the one the run "
                   "names).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
              show_default=True, help="Torch device for the planner (auto: cuda when present).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@handle_errors
def evaluate_cmd(run, world, output, distance, dataset, device, as_json, **kw):
    """Drive RUN's planner closed-loop in WORLD, with the straight line and an oracle on the
    same episodes: success rate, SPL, collisions and timeouts."""
    from ipmap.train import require_torch

    require_torch()
    from ipmap.train.evaluate import EvalConfig, evaluate_run

    lo, hi = parse_floats(distance, (2,), "--distance") or (3.0, 15.0)
    cfg = EvalConfig(distance_m=(lo, hi), **kw)
    s = evaluate_run(run, world, output, cfg, dataset=dataset, device=device,
                     progress_factory=progress)
    summary = {"output": s["output"], "episodes": s["episodes"]}
    for name, t in s["totals"].items():
        summary[name] = {k: t[k] for k in ("success_rate", "spl", "collision_rate",
                                           "timeout_rate", "left_floor_rate")}
    summary["planning steps per s"] = s["timing"]["planner_steps_per_s"]
    echo_summary(f"evaluated: {output}", summary, as_json)
