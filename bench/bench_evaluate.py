"""Closed-loop evaluation of a planner trained for a fixed CPU budget, in unseen worlds.

1. Build the synthetic training dataset of ``bench_train.py`` (garages with seeds 0..envs-1).
2. Train a planner for ``--budget-cpu-s`` seconds of *process CPU time* (not wall time: the
   machine may be shared). The trainer's clock is switched to ``time.process_time`` and the
   data is loaded in the training process (``workers=0``), so the budget counts all the work
   of training, loading and validation, and nothing of other processes.
3. Evaluate closed-loop (``ipmap.train.evaluate``) in unseen garages: other seeds, and a
   denser layout with more boxes and pillars, the planner against the straight line to the
   goal and the oracle that follows the shortest path on the true map. Every episode's
   straight line to the goal is blocked (``require_obstacle``), as the issue's target asks.

    python bench/bench_evaluate.py [--budget-cpu-s 600] [--envs 2] [--episodes 20]
        [--workdir /tmp/ipmap-bench-eval] [--stage all|train|eval] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

#: Unseen evaluation worlds: (name, generator seed, boxes, pillars). Training uses seeds < 100.
EVAL_WORLDS = (("garage100", 100, 24, 10), ("garage101", 101, 24, 10),
               ("dense102", 102, 34, 16), ("dense103", 103, 34, 16))


class _ProcessClock:
    """Stands in for the ``time`` module inside the trainer: its ``perf_counter`` is this
    process's CPU time (all threads), so ``max_seconds`` is a CPU budget."""

    perf_counter = staticmethod(time.process_time)


def train_cpu_budget(ds: Path, run: Path, budget_s: float, width: int, threads: int) -> dict:
    import torch

    import ipmap.train.loop as loop
    from ipmap.train.config import TrainConfig

    torch.set_num_threads(threads)
    # The best trainer setting of bench_train.py so far (bev input, hard samples drawn 3x,
    # cosine schedule, mirroring).
    cfg = TrainConfig(image_size=(96, 160), batch_size=16, lr=1e-3, workers=0, epochs=1000,
                      encoder_width=width, preview_samples=2, lr_schedule="cosine",
                      warmup_steps=100, input="bev", hard_weight=3.0, mirror=True,
                      max_seconds=budget_s)
    real_time = loop.time
    loop.time = _ProcessClock
    try:
        cpu0, wall0 = time.process_time(), time.perf_counter()
        summary = loop.train(ds, run, cfg, log=print)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    finally:
        loop.time = real_time
    rec = [json.loads(x) for x in (run / "metrics.jsonl").read_text().split("\n") if x]
    v = rec[-1]["val"]
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    print(f"trained {summary['steps']} steps ({summary['epochs_done']} epochs) in {cpu:.0f} s "
          f"process CPU time, {wall:.0f} s wall (child processes: "
          f"{children.ru_utime + children.ru_stime:.0f} s CPU); open-loop val collisions: "
          f"planner {v['collision_fraction']:.1%}, straight lines "
          f"{v['straight_line_collision_fraction']:.1%}")
    return summary


def write_eval_worlds(work: Path) -> list[Path]:
    from ipmap.iplanner_io import write_text_atomic
    from ipmap.synth import make_scene

    out = []
    for name, seed, boxes, pillars in EVAL_WORLDS:
        spec = make_scene(seed, n_boxes=boxes, n_pillars=pillars)
        path = work / "worlds" / name / "scene.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps({"seed": seed, "frames": 0,
                                            "spec": spec.to_json()}, indent=1))
        out.append(path)
    return out


def evaluate_worlds(run: Path, worlds: list[Path], work: Path, episodes: int,
                    threads: int) -> None:
    import torch

    from ipmap.train.evaluate import EvalConfig, evaluate_run

    torch.set_num_threads(threads)
    totals: dict[str, dict[str, list[float]]] = {}
    plan_s = plan_steps = 0.0
    for k, world in enumerate(worlds):
        cfg = EvalConfig(episodes=episodes, seed=k, require_obstacle=True, figures=2)
        t0 = time.process_time()
        result = evaluate_run(run, world, work / "eval" / world.parent.name, cfg)
        print(f"{world.parent.name}: {episodes} episodes in {time.process_time() - t0:.0f} s "
              f"CPU")
        for name, s in result["totals"].items():
            print(f"  {name:>9}: success {s['success_rate']:.0%}, SPL {s['spl']:.2f}, "
                  f"collisions {s['collision_rate']:.0%}, timeouts {s['timeout_rate']:.0%}")
            acc = totals.setdefault(name, {"success": [], "spl": []})
            acc["success"] += [e["result"] == "success" for e in result["episodes"][name]]
            acc["spl"] += [e["spl"] for e in result["episodes"][name]]
        plan_s += result["timing"]["planner_step_s"] * result["timing"]["planner_steps"]
        plan_steps += result["timing"]["planner_steps"]
    print(f"all {len(worlds)} unseen worlds, {len(worlds) * episodes} episodes, each with an "
          "obstacle on the straight line:")
    for name, acc in totals.items():
        n = len(acc["success"])
        print(f"  {name:>9}: success {sum(acc['success']) / n:.1%}, SPL "
              f"{sum(acc['spl']) / n:.3f}")
    s_plan = sum(totals["planner"]["success"]) / max(len(totals["planner"]["success"]), 1)
    s_line = sum(totals["straight"]["success"]) / max(len(totals["straight"]["success"]), 1)
    ratio = s_plan / s_line if s_line > 0 else float("inf")
    print(f"  planner / straight-line success: {ratio:.2f}x (target >= 1.5x)")
    print(f"  planning steps (render + network + bookkeeping): {plan_steps / plan_s:.1f} per "
          "CPU second")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget-cpu-s", type=float, default=600.0,
                    help="Training budget in process CPU seconds.")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--envs", type=int, default=2, help="Training garages (seeds 0..N-1).")
    ap.add_argument("--width", type=int, default=32, help="Encoder width.")
    ap.add_argument("--episodes", type=int, default=20, help="Episodes per evaluation world.")
    ap.add_argument("--threads", type=int, default=1, help="torch threads.")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench-eval"))
    ap.add_argument("--stage", choices=["all", "train", "eval"], default="all",
                    help="train: dataset and training only; eval: evaluate WORKDIR/run.")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    run = args.workdir / "run"
    if args.stage in ("all", "train"):
        from bench_train import make_dataset

        ds = args.workdir / "ds"
        if not (ds / "manifest.json").exists():
            t0 = time.perf_counter()
            ds = make_dataset(args.workdir, args.frames, args.envs)
            print(f"dataset: {time.perf_counter() - t0:.0f} s wall")
        train_cpu_budget(ds, run, args.budget_cpu_s, args.width, args.threads)
    if args.stage in ("all", "eval"):
        evaluate_worlds(run, write_eval_worlds(args.workdir), args.workdir, args.episodes,
                        args.threads)


if __name__ == "__main__":
    main()
