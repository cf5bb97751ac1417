"""Cost map stage timings on the synthetic scene.

Fuses the garage (default 1000 frames), tiles the cloud 2x2 to cover a >= 40 m x 40 m map,
then times terrain analysis + 2-D layers at 0.05 m, and the 3-D ESDF of a 20 m x 20 m x 4 m
volume at 0.05 m. A naive scipy-only pipeline (binned_statistic_2d per-cell minimum with a
generic_filter neighbourhood, the same EDT) runs in the same process for the ratio, and so
does the previous 3-D ESDF (two scipy EDTs over the whole box).

``--baseline DIR`` also times the same map build with another ipmap checkout (e.g. the
previous release) in a subprocess, alternating with this one, and prints the ratio.

    python bench/bench_costmap.py [--frames 1000] [--baseline ../ipmap-old] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

# As the ipmap command does (cli/__init__.py): no transparent huge pages for numpy's arrays,
# which made first builds 2-3x slower on the VMs measured; set before numpy is imported, and
# inherited by the child processes. An explicit NUMPY_MADVISE_HUGEPAGE wins.
os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
# and OpenBLAS with one thread, whose idle pool threads would spin on the second core
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def naive_pipeline(pts: np.ndarray, res: float) -> float:
    from scipy import ndimage, stats

    t0 = time.perf_counter()
    lo, hi = pts[:, :2].min(0) - 1, pts[:, :2].max(0) + 1
    nx, ny = np.ceil((hi - lo) / res).astype(int)
    low, _, _, _ = stats.binned_statistic_2d(
        pts[:, 0],
        pts[:, 1],
        pts[:, 2],
        "min",
        bins=[nx, ny],
        range=[[lo[0], hi[0]], [lo[1], hi[1]]],
    )
    filled = np.where(np.isfinite(low), low, np.inf)
    local_min = ndimage.generic_filter(filled, np.min, size=9, mode="nearest")
    ground = np.where(np.isfinite(low) & (low - local_min < 0.4), low, np.nan)
    _, idx = ndimage.distance_transform_edt(np.isnan(ground), return_indices=True)
    g = ground[idx[0], idx[1]]
    ij = np.clip(((pts[:, :2] - lo) / res).astype(int), 0, [nx - 1, ny - 1])
    hag = pts[:, 2] - g[ij[:, 0], ij[:, 1]]
    obst = np.zeros((nx, ny), bool)
    sel = (hag > 0.2) & (hag < 0.7)
    obst[ij[sel, 0], ij[sel, 1]] = True
    ndimage.distance_transform_edt(~obst)
    ndimage.distance_transform_edt(obst)
    return time.perf_counter() - t0


_TIME_BUILD = """
import sys, time, numpy as np
from ipmap.maps.build import MapConfig, build_cost_map
pts = np.load(sys.argv[1])
cfg = MapConfig()
cfg.cost.model = sys.argv[2]
if cfg.cost.model == "iplanner":
    cfg.terrain.mode = "absolute"
t = time.perf_counter()
build_cost_map(pts, cfg)  # first map in the process: fresh pages, kernels loaded
t1 = time.perf_counter()
build_cost_map(pts, cfg)
print(t1 - t, time.perf_counter() - t1)
"""


def time_build(pythonpath: Path, cloud: Path, model: str) -> tuple[float, float]:
    """Seconds of the first and the second map build (``esdf`` with relative terrain, or
    ``iplanner`` with absolute terrain) in a fresh interpreter with the ipmap found at
    ``pythonpath``."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    out = subprocess.run(
        [sys.executable, "-c", _TIME_BUILD, str(cloud), model],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    first, second = out.strip().splitlines()[-1].split()
    return float(first), float(second)


def scipy_esdf_3d(occ: np.ndarray, voxel_m: float) -> np.ndarray:
    """The previous 3-D ESDF: two scipy EDTs over the whole box, centre-to-centre minus half
    a voxel."""
    from scipy import ndimage

    outside = ndimage.distance_transform_edt(~occ, sampling=voxel_m)
    inside = ndimage.distance_transform_edt(occ, sampling=voxel_m)
    return np.where(occ, -(inside - voxel_m / 2), outside - voxel_m / 2).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench"))
    ap.add_argument("--baseline", type=Path, help="another ipmap checkout to compare with")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from ipmap.config import FusionConfig
    from ipmap.fusion.voxels import fuse
    from ipmap.maps.build import MapConfig, build_cost_map
    from ipmap.maps.esdf import esdf_3d
    from ipmap.sim.synth import write_demo_scene
    from ipmap.sources import open_source

    folder = args.workdir / f"garage_{args.frames}"
    if not (folder / "depth" / f"{args.frames - 1}.png").is_file():
        write_demo_scene(folder, seed=0, n_frames=args.frames)
    t = time.perf_counter()
    res = fuse(open_source(folder), FusionConfig(voxel_size_m=0.05))
    t_fuse = time.perf_counter() - t
    span = res.points[:, :2].max(0) - res.points[:, :2].min(0) + 0.5
    tiles = [res.points + [dx * span[0], dy * span[1], 0] for dx in (0, 1) for dy in (0, 1)]
    big = np.vstack(tiles)
    ext = big[:, :2].max(0) - big[:, :2].min(0)
    print(f"fusion of {args.frames} frames: {t_fuse:.2f} s, {len(res.points) / 1e6:.2f} M voxels")
    print(f"tiled cloud: {len(big) / 1e6:.2f} M points, {ext[0]:.1f} m x {ext[1]:.1f} m")
    for model in ("esdf", "iplanner"):
        cfg = MapConfig()
        cfg.cost.model = model
        t = time.perf_counter()
        _, summary = build_cost_map(big, cfg)
        total = time.perf_counter() - t
        st = summary["stage_seconds"]
        print(
            f"  {model:8s} map {summary['grid_cells']} cells: total {total:.3f} s "
            f"({', '.join(f'{k} {v:.3f}' for k, v in st.items())})"
        )
    t_naive = naive_pipeline(big, 0.05)
    cfg = MapConfig()
    t = time.perf_counter()
    build_cost_map(big, cfg)
    t_ours = time.perf_counter() - t
    print(
        f"  naive scipy-only terrain + ESDF: {t_naive:.3f} s; ipmap esdf pipeline "
        f"{t_ours:.3f} s; ratio naive / ipmap = {t_naive / t_ours:.1f}"
    )
    if args.baseline is not None:
        root = Path(__file__).resolve().parents[1]
        cloud = args.workdir / f"tiled_{args.frames}.npy"
        np.save(cloud, big)
        for model in ("esdf", "iplanner"):
            ours, base = [], []
            for _ in range(args.repeats):  # alternate, so that load on the machine hits both
                base.append(time_build(args.baseline, cloud, model))
                ours.append(time_build(root, cloud, model))
            for k, what in ((0, "first map in a fresh process"), (1, "second map")):
                o, b = min(v[k] for v in ours), min(v[k] for v in base)
                print(
                    f"  {model} map build, {what}, best of {args.repeats}: this checkout "
                    f"{o:.3f} s, baseline {b:.3f} s, ratio {o / b:.2f} (all: "
                    f"{', '.join(f'{v[k]:.2f}' for v in ours)} / "
                    f"{', '.join(f'{v[k]:.2f}' for v in base)})"
                )
    # 3-D ESDF of a 20 x 20 x 4 m volume at 0.05 m, to the fused points' surface
    lo = np.array([-10.0, -10.0, -0.5])
    hi = lo + [20.0, 20.0, 4.0]
    esdf_3d(None, 0.05, lo, lo + 1.0, points=res.points)  # compile the kernels once
    t = time.perf_counter()
    sdf, _ = esdf_3d(None, 0.05, lo, hi, points=res.points)
    t_ours = time.perf_counter() - t
    occ = np.zeros(sdf.shape, bool)
    v = res.voxel_coords - np.floor(lo / 0.05).astype(np.int64)
    ok = np.all((v >= 0) & (v < sdf.shape), axis=1)
    occ[v[ok, 0], v[ok, 1], v[ok, 2]] = True
    t = time.perf_counter()
    scipy_esdf_3d(occ, 0.05)
    t_scipy = time.perf_counter() - t
    print(
        f"3-D ESDF {sdf.shape[0]}x{sdf.shape[1]}x{sdf.shape[2]} "
        f"({sdf.size / 1e6:.1f} M voxels): {t_ours:.2f} s "
        f"(previous: two scipy EDTs {t_scipy:.2f} s)"
    )


if __name__ == "__main__":
    main()
