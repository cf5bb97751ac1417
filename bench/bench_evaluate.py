"""Closed-loop evaluation of a planner trained for a fixed CPU budget, in unseen worlds.

1. Build a synthetic training dataset: garages with seeds 0..envs-1 (``bench_train.py``'s
   generator), the robot driving a tour of shortest paths between random waypoints that
   weaves among the obstacles (``--train-paths tour``; ``loop``: the elliptic loop they are
   kept 1.3 m clear of), goals sampled on the map 2-8 m ahead.
2. Train a planner for ``--budget-cpu-s`` seconds of *process CPU time* (not wall time: the
   machine may be shared). The trainer's clock is switched to ``time.process_time`` and the
   data is loaded in the training process (``workers=0``), so the budget counts all the work
   of training, loading and validation, and nothing of other processes. The loss samples
   the descent cost inside obstacles (``--descent-slope``, :func:`ipmap.train.cost.descent_cost`).
3. Evaluate closed-loop (``ipmap.train.evaluate``) in unseen garages: other seeds, and a
   denser layout with more boxes and pillars, the planner against the straight line to the
   goal and the oracle that follows the shortest path on the true map, on episodes sampled
   3-15 m apart; the totals are also split by whether an obstacle lies between start and
   goal (the straight line, robot radius included, hits it: there it fails by definition).

    python bench/bench_evaluate.py [--budget-cpu-s 600] [--envs 6] [--frames 400]
        [--train-paths tour|loop] [--descent-slope 20] [--width 16] [--episodes 25]
        [--workdir /tmp/ipmap-bench-eval] [--stage all|train|eval] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

#: Unseen evaluation worlds: (name, generator seed, boxes, pillars). Training uses seeds < 100.
EVAL_WORLDS = (
    ("garage100", 100, 24, 10),
    ("garage101", 101, 24, 10),
    ("dense102", 102, 34, 16),
    ("dense103", 103, 34, 16),
)


class _ProcessClock:
    """Stands in for the ``time`` module inside the trainer: its ``perf_counter`` is this
    process's CPU time (all threads), so ``max_seconds`` is a CPU budget."""

    perf_counter = staticmethod(time.process_time)


def train_cpu_budget(
    ds: Path, run: Path, budget_s: float, width: int, threads: int, **overrides
) -> dict:
    import torch

    import ipmap.train.loop as loop
    from ipmap.train.config import TrainConfig

    torch.set_num_threads(threads)
    # The best trainer setting of bench_train.py so far (bev input, hard samples drawn 3x,
    # cosine schedule, mirroring).
    cfg = TrainConfig(
        image_size=(96, 160),
        batch_size=16,
        lr=1e-3,
        workers=0,
        epochs=1000,
        encoder_width=width,
        preview_samples=2,
        lr_schedule="cosine",
        warmup_steps=100,
        input="bev",
        hard_weight=3.0,
        mirror=True,
        max_seconds=budget_s,
    )
    cfg = replace(cfg, **overrides)
    real_time = loop.time
    loop.time = _ProcessClock
    try:
        cpu0, wall0 = time.process_time(), time.perf_counter()
        summary = loop.train(ds, run, cfg, log=print, overwrite=True)  # the bench's own run
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    finally:
        loop.time = real_time
    rec = [json.loads(x) for x in (run / "metrics.jsonl").read_text().split("\n") if x]
    v = rec[-1]["val"]
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(
        f"trained {summary['steps']} steps ({summary['epochs_done']} epochs) in {cpu:.0f} s "
        f"process CPU time, {wall:.0f} s wall (child processes: "
        f"{children.ru_utime + children.ru_stime:.0f} s CPU); open-loop val collisions: "
        f"planner {v['collision_fraction']:.1%}, straight lines "
        f"{v['straight_line_collision_fraction']:.1%}"
    )
    return summary


def write_eval_worlds(work: Path) -> list[Path]:
    from ipmap.formats.iplanner_text import write_text_atomic
    from ipmap.sim.synth import make_scene

    out = []
    for name, seed, boxes, pillars in EVAL_WORLDS:
        spec = make_scene(seed, n_boxes=boxes, n_pillars=pillars)
        path = work / "worlds" / name / "scene.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(
            path, json.dumps({"seed": seed, "frames": 0, "spec": spec.to_json()}, indent=1)
        )
        out.append(path)
    return out


def evaluate_worlds(run: Path, worlds: list[Path], work: Path, episodes: int, threads: int) -> None:
    import torch

    from ipmap.train.evaluate import PLANNERS, EvalConfig, evaluate_run, totals

    torch.set_num_threads(threads)
    rows: list[dict] = []
    steps = wall = cpu = 0.0
    for k, world in enumerate(worlds):
        cfg = EvalConfig(episodes=episodes, seed=k, figures=2)
        t0 = time.process_time()
        result = evaluate_run(run, world, work / "eval" / world.parent.name, cfg)
        rows += result["rows"]
        blocked = sum(r["straight_line_blocked"] for r in result["rows"])
        print(
            f"{world.parent.name}: {episodes} episodes ({blocked} with the straight line "
            f"blocked) in {time.process_time() - t0:.0f} s CPU"
        )
        for name, s in result["totals"].items():
            print(
                f"  {name:>9}: success {s['success_rate']:.0%}, SPL {s['spl']:.2f}, "
                f"collisions {s['collision_rate']:.0%}, timeouts {s['timeout_rate']:.0%}"
            )
        t = result["timing"]
        steps += t["planner_steps"]
        wall += t["planner_step_s"] * t["planner_steps"]
        cpu += t["planner_step_cpu_s"] * t["planner_steps"]

    def table(sel, title: str) -> dict:
        sub = [r for r in rows if sel(r)]
        print(f"{title} ({len(sub)} episodes):")
        out = {}
        for name in PLANNERS:
            t = out[name] = totals(
                [{**r["planners"][name], "shortest_length_m": r["shortest_length_m"]} for r in sub]
            )
            if sub:
                print(
                    f"  {name:>9}: success {t['success_rate']:.1%}, SPL {t['spl']:.3f}, "
                    f"collisions {t['collision_rate']:.1%}, timeouts {t['timeout_rate']:.1%}"
                    f", left the floor {t['left_floor_rate']:.1%}"
                )
        return out

    every = table(lambda r: True, f"all {len(worlds)} unseen worlds")
    blocked = table(
        lambda r: r["straight_line_blocked"],
        "obstacle between start and goal (the straight line, robot radius included, hits it)",
    )
    table(lambda r: not r["straight_line_blocked"], "episodes whose straight line is free")
    a, b = every["planner"]["success_rate"], every["straight"]["success_rate"]
    print(
        f"planner / straight-line success, all episodes: {a / b if b else float('inf'):.2f}x "
        "(target >= 1.5x)"
    )
    if blocked["planner"]["episodes"]:
        print(
            f"obstacle between start and goal: planner {blocked['planner']['success_rate']:.1%}"
            f", straight line 0 % (it collides there by definition), oracle "
            f"{blocked['oracle']['success_rate']:.1%}"
        )
    print(
        f"planning steps (render, bev, network): {steps / wall:.1f} per wall second, "
        f"{steps / cpu:.1f} per CPU second ({threads} torch thread(s), shared machine)"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--budget-cpu-s", type=float, default=600.0, help="Training budget in process CPU seconds."
    )
    ap.add_argument("--frames", type=int, default=400, help="Frames per training garage.")
    ap.add_argument("--envs", type=int, default=6, help="Training garages (seeds 0..N-1).")
    ap.add_argument("--width", type=int, default=16, help="Encoder width.")
    ap.add_argument(
        "--train-clearance",
        type=float,
        default=1.3,
        help="Training garages keep their obstacles this far off the driven "
        "loop (1.3 m: bench_train.py's garages).",
    )
    ap.add_argument(
        "--train-paths",
        choices=["loop", "tour"],
        default="tour",
        help="Training garages' robot path: the elliptic loop clear of obstacles, "
        "or a tour of shortest paths weaving among them.",
    )
    ap.add_argument(
        "--descent-slope",
        type=float,
        default=20.0,
        help="TrainConfig.descent_slope: the training cost rises this much per "
        "metre into obstacles and unobserved space (0: the map's cost).",
    )
    ap.add_argument("--episodes", type=int, default=25, help="Episodes per evaluation world.")
    ap.add_argument("--threads", type=int, default=1, help="torch threads.")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench-eval"))
    ap.add_argument(
        "--stage",
        choices=["all", "train", "eval"],
        default="all",
        help="train: dataset and training only; eval: evaluate WORKDIR/run.",
    )
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    run = args.workdir / "run"
    if args.stage in ("all", "train"):
        from bench_train import make_dataset

        # One folder per dataset setting: a rerun reuses only a dataset made the same way.
        data = args.workdir / (
            f"data-{args.train_paths}-{args.envs}x{args.frames}-c{args.train_clearance:g}"
        )
        ds = data / "ds"
        if not (ds / "manifest.json").exists():
            t0 = time.perf_counter()
            ds = make_dataset(data, args.frames, args.envs, args.train_clearance, args.train_paths)
            print(f"dataset: {time.perf_counter() - t0:.0f} s wall")
        train_cpu_budget(
            ds, run, args.budget_cpu_s, args.width, args.threads, descent_slope=args.descent_slope
        )
    if args.stage in ("all", "eval"):
        evaluate_worlds(
            run, write_eval_worlds(args.workdir), args.workdir, args.episodes, args.threads
        )


if __name__ == "__main__":
    main()
