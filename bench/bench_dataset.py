"""Dataset export and random-access read throughput against an iPlanner PNG folder.

In one run on the synthetic scene (640x360): export frames/s per compression, then random
samples/s read with ``DatasetReader`` in one and two processes, next to reading the same
frames as PNG files (cv2.imread + conversion to metres) in the same random order.

    python bench/bench_dataset.py [--frames 300] [--reads 2000] [--workdir /tmp/ipmap-bench-ds]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def read_pngs(folder: str, frames: list[int]) -> float:
    t0 = time.perf_counter()
    for i in frames:
        mm = cv2.imread(f"{folder}/depth/{i}.png", cv2.IMREAD_UNCHANGED)
        z = mm.astype(np.float32) * np.float32(0.001)
        z[(mm == 0) | (z > 10.0)] = 0.0
    return time.perf_counter() - t0


def read_samples(path: str, idx: list[int]) -> float:
    from ipmap.dataset import DatasetReader

    reader = DatasetReader(path, split=None)
    t0 = time.perf_counter()
    for i in idx:
        reader[i]
    return time.perf_counter() - t0


def parallel(fn, arg: str, items: list[int], workers: int) -> float:
    """Wall time of ``workers`` processes sharing the items (pool start-up excluded)."""
    with ProcessPoolExecutor(workers, mp_context=get_context("fork")) as pool:
        list(pool.map(fn, [arg] * workers, [items[:1]] * workers))  # warm the workers
        t0 = time.perf_counter()
        list(pool.map(fn, [arg] * workers, [items[k::workers] for k in range(workers)]))
        return time.perf_counter() - t0


def main() -> None:
    from ipmap.config import ExportConfig
    from ipmap.dataset import DatasetReader, export_dataset
    from ipmap.maps.build import MapConfig
    from ipmap.maps.cost_models import CostConfig
    from ipmap.pipeline import build_map
    from ipmap.sim.synth import write_demo_scene

    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--reads", type=int, default=2000)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench-ds"))
    args = ap.parse_args()
    shutil.rmtree(args.workdir, ignore_errors=True)
    scene = write_demo_scene(args.workdir / "scene", seed=0, n_frames=args.frames)
    build_map(scene, args.workdir / "map", map_cfg=MapConfig(cost=CostConfig(resolution_m=0.1)))
    rng = np.random.default_rng(0)

    print(f"synthetic scene, {args.frames} frames 640x360, {args.reads} random reads")
    print(
        f"  {'store':<12} {'export f/s':>10} {'MB':>7} {'read 1p /s':>11} {'read 2p /s':>11}"
        f" {'vs PNG 1p':>9} {'vs PNG 2p':>9}"
    )
    for comp in ("zstd", "lz4", "lzf", "gzip", "none"):
        ds = args.workdir / f"ds_{comp}"
        t0 = time.perf_counter()
        s = export_dataset(
            scene, args.workdir / "map", ds, cfg=ExportConfig(compression=comp, val_fraction=0.0)
        )
        export_fps = args.frames / (time.perf_counter() - t0)
        n = len(DatasetReader(ds, split=None))
        idx = rng.integers(0, n, args.reads).tolist()
        frames = [int(DatasetReader(ds, split=None)[i].frame) for i in idx[:50]]
        frames = (frames * (args.reads // len(frames) + 1))[: args.reads]
        png1 = read_pngs(str(scene), frames)
        png2 = parallel(read_pngs, str(scene), frames, 2)
        ds1 = read_samples(str(ds), idx)
        ds2 = parallel(read_samples, str(ds), idx, 2)
        print(
            f"  {comp:<12} {export_fps:10.0f} {s['megabytes']:7.1f} {args.reads / ds1:11.0f}"
            f" {args.reads / ds2:11.0f} {png1 / ds1:9.2f} {png2 / ds2:9.2f}"
        )
    print(
        f"  {'PNG folder':<12} {'':>10} {'':>7} {args.reads / png1:11.0f} {args.reads / png2:11.0f}"
    )


if __name__ == "__main__":
    main()
