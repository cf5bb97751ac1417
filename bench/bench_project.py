"""``ipmap build`` of a many-environment project: jobs 1 against jobs 2, Ray against the pool.

Four synthetic garages (different seeds) are rendered once; then the same project is built
from scratch (``--force``) with the local pool at ``--jobs 1`` and ``--jobs 2`` and with the
Ray backend at 2 CPUs (a local instance, its start-up included and also shown apart), and a
last run with nothing changed shows what the up-to-date check costs.

    python bench/bench_project.py [--envs 4] [--frames 200] [--workdir /tmp/ipmap-bench-proj]
"""

from __future__ import annotations

import argparse
import resource
import shutil
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def cpu_seconds() -> float:
    """CPU time of this process and its finished children (the local pool's workers)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def timed_build(project, **kw) -> tuple[float, object]:
    from ipmap.project import build_project

    t0, c0 = time.perf_counter(), cpu_seconds()
    report = build_project(project, **kw)
    seconds = time.perf_counter() - t0
    report.cores_busy = (cpu_seconds() - c0) / seconds
    if not report.ok:
        bad = [r for r in report.results if not r.ok]
        raise SystemExit(f"build failed: {bad[0].name}: {bad[0].error}")
    return seconds, report


def main() -> None:
    from ipmap.project import load_project
    from ipmap.sim.synth import write_demo_scene

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench-proj"))
    ap.add_argument("--no-ray", action="store_true", help="Skip the Ray backend.")
    args = ap.parse_args()

    work = args.workdir
    shutil.rmtree(work, ignore_errors=True)
    for i in range(args.envs):
        write_demo_scene(work / "scenes" / f"g{i}", seed=10 + i, n_frames=args.frames)
    path = work / "project.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "defaults": {
                    "resolution": 0.05,
                    "export": {"goals": "costmap", "image_size": [180, 320]},
                },
                "environments": [
                    {"name": f"garage{i}", "input": f"scenes/g{i}"} for i in range(args.envs)
                ],
            }
        )
    )
    project = load_project(path)
    print(f"{args.envs} environments x {args.frames} frames (640x360), map 0.05 m, dataset 180x320")

    t1, r1 = timed_build(project, jobs=1, force=True)
    t2, r2 = timed_build(project, jobs=2, force=True)
    print(f"local --jobs 1: {t1:6.1f} s   {r1.cores_busy:.2f} cores busy (decoding threads)")
    print(
        f"local --jobs 2: {t2:6.1f} s   {r2.cores_busy:.2f} cores busy; speed-up "
        f"{t1 / t2:.2f}x (at most {2 / r1.cores_busy:.2f}x on 2 cores)"
    )
    tn, report = timed_build(project, jobs=2)
    assert all(r.status == "unchanged" for r in report.results)
    print(f"nothing changed: {tn:6.2f} s ({tn / t1:.1%} of a full build)")

    if not args.no_ray:
        try:
            import ray
        except ImportError:
            print("ray: not installed (pip install 'ipmap[ray]')")
            return
        t0 = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        t_init = time.perf_counter() - t0
        tr, _ = timed_build(project, jobs=2, backend="ray", force=True)
        ray.shutdown()
        print(
            f"ray (2 CPUs):   {tr:6.1f} s   {tr / t2:.2f}x the local pool's time "
            f"(+{t_init:.1f} s to start a local Ray instance, not included)"
        )


if __name__ == "__main__":
    main()
