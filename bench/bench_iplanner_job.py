"""The user's iPlanner job, timed against decoding its own PNGs in the same run.

Renders (or reuses) a synthetic 300-frame 640x360 CollectedData folder (``ipmap.sim.synth``), then
alternates, ``--repeats`` times:

- decoding its depth PNGs with OpenCV in this process (one thread): the yardstick;
- the whole job from the command line in a fresh process, timed from its start to its end
  (interpreter start-up and exit included):
  ``ipmap build-cost-map SRC -o MAP --cost-model iplanner --terrain absolute --iplanner-out OUT``
  (fresh output folders each time, so nothing is reused), with that process's CPU time and
  peak RSS;
- the same job stage by stage through the Python API in another fresh process: imports,
  fuse (with the PLY), map (cost map, map.h5, preview), writes (the TrainingData folder).

Prints seconds and ratios to the decode time of the same repeat, medians over repeats, and
peak memory. iPlanner's own ``data_generation.py`` took about 22-26x the decode time on the
machine of issue 15; 10x faster than iPlanner means <= 2.5x decode. ``--baseline DIR`` (another
ipmap checkout) runs its job too, the two taking turns, and prints their ratio: on a busy
machine the only comparison that means much.

    python bench/bench_iplanner_job.py [--frames 300] [--repeats 3] [--workdir /tmp/ipmap-bench]
                                       [--baseline DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

# As the ipmap command does (cli/__init__.py): no transparent huge pages for numpy's arrays,
# which made first builds 2-3x slower on the VMs measured; set before numpy is imported, and
# inherited by the child processes. An explicit NUMPY_MADVISE_HUGEPAGE wins.
os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
# and OpenBLAS with one thread, whose idle pool threads would spin on the second core
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
from _rss import own_peak_rss_mb, own_rss_mb  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
JOB_ARGS = ["--cost-model", "iplanner", "--terrain", "absolute"]


def cpu_seconds() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def decode_only(folder: Path, n: int) -> tuple[float, float]:
    """(wall, CPU) seconds to decode the n PNGs with OpenCV in this thread."""
    c0, t0 = cpu_seconds(), time.perf_counter()
    for i in range(n):
        cv2.imread(str(folder / "depth" / f"{i}.png"), cv2.IMREAD_UNCHANGED)
    return time.perf_counter() - t0, cpu_seconds() - c0


def run_cli(tree: Path, args: list[str]) -> dict:
    """``ipmap ARGS`` in a fresh process importing ipmap from ``tree``: wall seconds as the
    user sees them (interpreter start-up and exit included), the process's CPU seconds and
    peak RSS (MB), exit status."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    # the child's ru_maxrss is at least this process's memory at the fork (Linux carries it
    # across exec): a peak no higher than that would be this process's, not the job's
    parent_mb = own_rss_mb()
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli.main", *args],
        cwd=tree,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        sys.exit(f"ipmap {args[0]} ({tree}) failed ({proc.returncode}): {err.decode()[-400:]}")
    peak_mb = usage.ru_maxrss / 1024
    if peak_mb <= parent_mb + 1:
        sys.exit(f"ipmap {args[0]}: its peak memory cannot be told from this process's")
    return {
        "seconds": seconds,
        "cpu_seconds": usage.ru_utime + usage.ru_stime,
        "peak_rss_mb": peak_mb,
    }


def stages_child(src: str, map_dir: str, out: str) -> None:
    """The job's stages through the API, as ``build_map`` runs them, each timed."""

    t0 = time.perf_counter()
    import numpy as np

    from ipmap.config import SourceConfig, to_dict
    from ipmap.formats.iplanner_text import write_training_folder
    from ipmap.inspect.render import render_panel, write_png
    from ipmap.maps.build import MapConfig, build_cost_map
    from ipmap.maps.cost_models import CostConfig
    from ipmap.maps.terrain import TerrainConfig
    from ipmap.pipeline import default_fusion_config, fuse_source
    from ipmap.sources import open_source

    times = {"imports": time.perf_counter() - t0, "imports_cpu": cpu_seconds()}
    rss_imports = own_peak_rss_mb()
    map_cfg = MapConfig(terrain=TerrainConfig(mode="absolute"), cost=CostConfig(model="iplanner"))
    fus_cfg = default_fusion_config(map_cfg)
    t, c = time.perf_counter(), cpu_seconds()
    seq = open_source(src, SourceConfig())
    cloud = Path(map_dir) / "cloud.ply"
    Path(map_dir).mkdir(parents=True, exist_ok=True)
    result, _ = fuse_source(src, cloud, SourceConfig(), fus_cfg, seq=seq)
    times["fuse"], times["fuse_cpu"] = time.perf_counter() - t, cpu_seconds() - c
    rss = {"after_fuse": own_peak_rss_mb()}
    t, c = time.perf_counter(), cpu_seconds()
    traj = seq.T_world_cam[:, :3, 3]
    cm, _ = build_cost_map(
        result.points,
        map_cfg,
        base_heights=seq.T_world_base[:, 2, 3],
        trajectory_xyz=traj,
        metadata={"source": seq.describe(), "fusion_config": to_dict(fus_cfg)},
    )
    cm.save(Path(map_dir) / "map.h5")
    write_png(Path(map_dir) / "preview.png", render_panel(cm, trajectory=traj))
    times["map"], times["map_cpu"] = time.perf_counter() - t, cpu_seconds() - c
    rss["after_map"] = own_peak_rss_mb()
    t, c = time.perf_counter(), cpu_seconds()
    pts = result.points
    occ = pts[np.isin(cm.lookup("occupancy", pts[:, :2], outside=-1), (0, 1))]
    write_training_folder(
        Path(out), seq, cm, pts, occ, "tsdf1", map_cfg.cost.clear_distance_m, cloud_file=cloud
    )
    times["writes"], times["writes_cpu"] = time.perf_counter() - t, cpu_seconds() - c
    rss["after_writes"] = own_peak_rss_mb()
    times["total"] = time.perf_counter() - t0
    # The three text maps once more, by ipmap and by np.savetxt (one thread, CPU time).
    from ipmap.formats.iplanner_text import write_text_map

    maps = (cm.layer("cost"), cm.layer("ground_height"), occ)
    scratch = Path(out).parent / "text_maps.txt"
    c = time.thread_time()
    for a in maps:
        write_text_map(scratch, a)
    times["text_maps_cpu"] = time.thread_time() - c
    c = time.thread_time()
    for a in maps:
        np.savetxt(scratch, a)
    times["savetxt_cpu"] = time.thread_time() - c
    scratch.unlink()
    print(
        json.dumps(
            {
                **times,
                "peak_rss_mb_by_stage": {"imports": rss_imports, **rss},
                "voxels": len(pts),
                "map_cells": int(cm.grid.shape[0] * cm.grid.shape[1]),
                "peak_rss_mb": own_peak_rss_mb(),
            }
        )
    )


def run_child(*args: str, tree: Path = ROOT) -> dict:
    """Run this script's child mode in a fresh process, importing ipmap from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, __file__, *args],
        check=True,
        capture_output=True,
        text=True,
        cwd=tree,
        env=env,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench"))
    ap.add_argument(
        "--baseline",
        type=Path,
        help="another ipmap checkout: its job runs alternately with this one's, "
        "for a comparison within one run on a busy machine",
    )
    ap.add_argument("--stages-child", nargs=3)
    args = ap.parse_args()
    if args.stages_child:
        stages_child(*args.stages_child)
        return
    from ipmap.sim.synth import write_demo_scene

    folder = args.workdir / f"garage_{args.frames}"
    if not (folder / "depth" / f"{args.frames - 1}.png").is_file():
        print(f"rendering {args.frames} frames into {folder} ...", flush=True)
        write_demo_scene(folder, seed=0, n_frames=args.frames)
    n = args.frames
    decode_only(folder, n)  # warm the page cache
    scratch = args.workdir / "job"
    rows = []
    for rep in range(args.repeats):
        shutil.rmtree(scratch, ignore_errors=True)
        scratch.mkdir(parents=True)
        t_decode, c_decode = decode_only(folder, n)

        def cli_job(tree: Path, out: Path) -> dict:
            return run_cli(
                tree,
                [
                    "build-cost-map",
                    str(folder),
                    "-o",
                    str(out / "map"),
                    *JOB_ARGS,
                    "--iplanner-out",
                    str(out / "TrainingData" / "env"),
                    "--json",
                ],
            )

        # with a baseline, the two jobs take turns going first
        base = None
        if args.baseline and rep % 2:
            base = cli_job(args.baseline.resolve(), scratch / "base")
        job = cli_job(ROOT, scratch)
        if args.baseline and base is None:
            base = cli_job(args.baseline.resolve(), scratch / "base")
        job["baseline"] = base
        stages = run_child(
            "--stages-child",
            str(folder),
            str(scratch / "map2"),
            str(scratch / "TrainingData2" / "env"),
        )
        job["decode_cpu"] = c_decode
        rows.append((t_decode, job, stages))
        print(
            f"run {rep + 1}: decode {t_decode:.2f} s; job {job['seconds']:.2f} s "
            f"({job['seconds'] / t_decode:.2f}x), peak {job['peak_rss_mb']:.0f} MB; stages "
            + ", ".join(
                f"{k} {stages[k]:.2f} s ({stages[k] / t_decode:.2f}x)"
                for k in ("imports", "fuse", "map", "writes")
            ),
            flush=True,
        )
    shutil.rmtree(scratch, ignore_errors=True)

    def med(values: list[float]) -> str:
        return (
            f"{statistics.median(values):.2f} (range {min(values):.2f}-{max(values):.2f})"
            if len(values) > 1
            else f"{values[0]:.2f}"
        )

    t_dec = [r[0] for r in rows]
    print(
        f"\n{n} frames 640x360, {rows[-1][2]['voxels'] / 1e6:.2f} M voxels, "
        f"{rows[-1][2]['map_cells'] / 1e6:.2f} M map cells"
    )
    print(f"decode PNGs only (OpenCV, 1 thread): {med(t_dec)} s")
    job_ratios = [r[1]["seconds"] / r[0] for r in rows]
    print(
        f"whole job (CLI, start-up included) / decode: {med(job_ratios)}; "
        f"{med([r[1]['seconds'] for r in rows])} s"
    )
    if args.baseline:
        pairs = [(r[1], r[1]["baseline"], r[0]) for r in rows]
        print(
            f"baseline {args.baseline}, the same job / decode: "
            f"{med([b['seconds'] / d for _, b, d in pairs])}; this / baseline: wall "
            f"{med([j['seconds'] / b['seconds'] for j, b, _ in pairs])}, CPU "
            f"{med([j['cpu_seconds'] / b['cpu_seconds'] for j, b, _ in pairs])}; "
            f"baseline peak RSS {max(b['peak_rss_mb'] for _, b, _ in pairs):.0f} MB"
        )
    print(
        "whole job, CPU time (all threads, start-up included) / decode CPU time: "
        f"{med([r[1]['cpu_seconds'] / r[1]['decode_cpu'] for r in rows])}"
    )
    for k in ("imports", "fuse", "map", "writes"):
        print(
            f"  {k:<8} / decode: {med([r[2][k] / r[0] for r in rows])}; "
            f"{med([r[2][k] for r in rows])} s; CPU / decode CPU "
            f"{med([r[2][k + '_cpu'] / r[1]['decode_cpu'] for r in rows])}"
        )
    print(
        "text maps (cost, ground, map cloud), CPU time np.savetxt / ipmap: "
        f"{med([r[2]['savetxt_cpu'] / r[2]['text_maps_cpu'] for r in rows])}"
    )
    print(
        f"peak RSS: job {max(r[1]['peak_rss_mb'] for r in rows):.0f} MB, "
        f"stages {max(r[2]['peak_rss_mb'] for r in rows):.0f} MB (after "
        + ", ".join(
            f"{k.replace('after_', '')} {v:.0f}"
            for k, v in rows[-1][2]["peak_rss_mb_by_stage"].items()
        )
        + ")"
    )


if __name__ == "__main__":
    main()
