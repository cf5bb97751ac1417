"""Trainer throughput and a functional check on the synthetic scene (CPU here).

1. Steps/s and samples/s at 96x160 and 360x640 (ResNet-18 width 64), and the share of the
   step time spent waiting for the data loader (2 worker processes).
2. Train on a synthetic dataset of ``--envs`` garages with goals sampled on the map for a fixed
   time budget, then report on the validation split the fraction of predicted paths that
   enter obstacles (cost above the collision threshold) next to straight lines to the goal.

    python bench/bench_train.py [--budget-s 600] [--envs 2] [--workdir /tmp/ipmap-bench-train]
        [--lr 1e-3] [--lr-schedule constant|cosine] [--hard-weight W] [--mirror]
        [--goal-channel] [--input depth|bev] [--width W] [--skip-throughput]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def tour_scene(
    spec, length_m: float, seed: int, robot_radius_m: float = 0.3, margin_m: float = 0.25
):
    """``spec`` with its robot path replaced by a tour of the free space (shortest paths
    between random waypoints, :func:`ipmap.sim.world.tour`) at least ``length_m`` long."""
    from dataclasses import replace

    from ipmap.sim.world import FreeSpace, WorldConfig, load_scene, tour

    world = load_scene(
        Path(f"<scene {spec.seed}>"), WorldConfig(resolution_m=0.1), {"spec": spec.to_json()}
    )
    poly = tour(FreeSpace(world, robot_radius_m, margin_m), length_m, seed)
    return replace(spec, path_xy=tuple((float(x), float(y)) for x, y in poly))


def make_dataset(
    work: Path,
    frames: int,
    envs: int,
    clearance_m: float = 1.3,
    paths: str = "loop",
    frame_spacing_m: float = 0.4,
) -> Path:
    """Garages of seeds 0..envs-1, their obstacles ``clearance_m`` off the elliptic loop; the
    robot drives the loop (``paths = "loop"``) or a tour weaving among the obstacles
    (``"tour"``, one frame every ``frame_spacing_m``)."""
    from ipmap.config import ExportConfig
    from ipmap.dataset import export_dataset
    from ipmap.maps.build import MapConfig
    from ipmap.maps.cost_models import CostConfig
    from ipmap.pipeline import build_map
    from ipmap.sim.synth import make_scene, write_demo_scene

    ds = work / "ds"
    for seed in range(envs):
        spec = make_scene(seed, clearance_m=clearance_m)
        if paths == "tour":
            spec = tour_scene(spec, frames * frame_spacing_m, seed)
        scene = write_demo_scene(work / f"scene{seed}", seed=seed, n_frames=frames, spec=spec)
        build_map(scene, work / f"map{seed}", map_cfg=MapConfig(cost=CostConfig(resolution_m=0.1)))
        export_dataset(
            scene,
            work / f"map{seed}",
            ds,
            cfg=ExportConfig(
                env_name=f"garage{seed}",
                goals="costmap",
                goal_distance_m=(2.0, 8.0),
                image_size=(96, 160),
                segment_frames=30,
                val_fraction=0.2,
            ),
        )
    return ds


def throughput(ds: Path, size: tuple[int, int], batch: int, steps: int) -> dict:
    import torch

    from ipmap.train.config import TrainConfig
    from ipmap.train.cost import CostField
    from ipmap.train.data import PlannerDataset
    from ipmap.train.loop import Planner, _loader

    cfg = TrainConfig(image_size=size, batch_size=batch, workers=2, collision_cost=1.0)
    data = PlannerDataset(ds, "train", size)
    fields = [CostField(data.reader.cost_map(k), "cpu") for k in range(len(data.reader.envs))]
    planner = Planner(cfg, torch.device("cpu"), fields)
    opt = torch.optim.AdamW(planner.net.parameters(), lr=1e-4)
    it = iter(_loader(data, cfg, True, 0))
    next(it)  # workers started
    wait = work = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        batch_data = next(it)
        t1 = time.perf_counter()
        _, _, c = planner.run(batch_data)
        opt.zero_grad()
        c.total.mean().backward()
        opt.step()
        t2 = time.perf_counter()
        wait += t1 - t0
        work += t2 - t1
    total = wait + work
    return {
        "size": f"{size[0]}x{size[1]}",
        "batch": batch,
        "steps_per_s": steps / total,
        "samples_per_s": steps * batch / total,
        "loader_share": wait / total,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget-s", type=float, default=600.0)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--envs", type=int, default=2, help="Synthetic garages (seeds 0..N-1).")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench-train"))
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-schedule", choices=["constant", "cosine"], default="constant")
    ap.add_argument("--hard-weight", type=float, default=1.0)
    ap.add_argument("--mirror", action="store_true")
    ap.add_argument("--goal-channel", action="store_true")
    ap.add_argument("--input", choices=["depth", "bev"], default="depth")
    ap.add_argument("--width", type=int, default=32, help="Encoder width.")
    ap.add_argument("--skip-throughput", action="store_true")
    args = ap.parse_args()
    shutil.rmtree(args.workdir, ignore_errors=True)
    args.workdir.mkdir(parents=True)
    ds = make_dataset(args.workdir, args.frames, args.envs)
    if not args.skip_throughput:
        print("throughput (ResNet-18 width 64, CPU, 2 loader workers):")
    for size, batch, steps in (
        () if args.skip_throughput else (((96, 160), 16, 10), ((360, 640), 4, 3))
    ):
        r = throughput(ds, size, batch, steps)
        print(
            f"  {r['size']:>8} batch {r['batch']:>2}: {r['steps_per_s']:.2f} steps/s, "
            f"{r['samples_per_s']:.1f} samples/s, loader {r['loader_share']:.1%} of step time"
        )

    from ipmap.train.config import TrainConfig
    from ipmap.train.loop import train

    cfg = TrainConfig(
        image_size=(96, 160),
        batch_size=16,
        lr=args.lr,
        workers=2,
        epochs=1000,
        encoder_width=args.width,
        preview_samples=4,
        lr_schedule=args.lr_schedule,
        input=args.input,
        warmup_steps=100 if args.lr_schedule == "cosine" else 0,
        hard_weight=args.hard_weight,
        mirror=args.mirror,
        goal_channel=args.goal_channel,
    )
    t0 = time.perf_counter()
    summary = train(ds, args.workdir / "run", replace(cfg, max_seconds=args.budget_s), log=print)
    rec = [
        json.loads(x) for x in (args.workdir / "run" / "metrics.jsonl").read_text().split("\n") if x
    ]
    v0, v = rec[0]["val"], rec[-1]["val"]
    print(
        f"functional check: {summary['steps']} steps in {time.perf_counter() - t0:.0f} s "
        f"({summary['epochs_done']} epochs, {summary['train_samples']} train / "
        f"{summary['val_samples']} val samples)"
    )
    print(
        f"  val paths entering obstacles: planner {v['collision_fraction']:.1%} (after epoch 1: "
        f"{v0['collision_fraction']:.1%}), straight lines "
        f"{v['straight_line_collision_fraction']:.1%}"
    )
    terms = {k: round(v[k], 4) for k in ("total", "obstacle", "goal", "motion", "fear")}
    print(f"  val loss terms: {json.dumps(terms)}")
    print(
        f"  fear accuracy {v['fear_accuracy']:.1%}; previews in {args.workdir / 'run' / 'previews'}"
    )


if __name__ == "__main__":
    main()
