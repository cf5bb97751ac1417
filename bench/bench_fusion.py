"""Fusion throughput and memory on the synthetic scene (640x360).

Prints, in one run: time to merely decode the PNGs with OpenCV, time to fuse the same
frames, their ratio, and peak RSS of fusion runs over 250 and 1000 frames (each in a fresh
process, so the peaks are comparable), and of the first 250 frames fused four times over:
1000 frames of one map, which must take no more memory than 250 of it. With
``--repeats N`` decoding and fusing alternate N times and the median ratio is printed too:
on a shared machine single timings drift by 10 % or more.

    python bench/bench_fusion.py [--frames 1000] [--repeats 1] [--workdir /tmp/ipmap-bench]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2


def decode_only(folder: Path, n: int, reuse_buffer: bool = False) -> float:
    """Seconds to decode the first n PNGs with OpenCV. ``reuse_buffer``: into one
    preallocated image (OpenCV >= 4.10), the fastest plain decode; a fresh image per call
    costs page faults that the allocator only sometimes avoids."""
    dst = cv2.imread(str(folder / "depth" / "0.png"), cv2.IMREAD_UNCHANGED) \
        if reuse_buffer else None
    t0 = time.perf_counter()
    for i in range(n):
        path = str(folder / "depth" / f"{i}.png")
        if dst is None:
            cv2.imread(path, cv2.IMREAD_UNCHANGED)
        else:
            cv2.imread(path, dst, cv2.IMREAD_UNCHANGED)
    return time.perf_counter() - t0


def fuse_child(folder: str, n: int, laps: int = 1) -> None:
    """Fuse the first n frames, ``laps`` times over (the same map seen again)."""
    import dataclasses

    import numpy as np

    from ipmap.config import FusionConfig, SourceConfig
    from ipmap.fusion import fuse
    from ipmap.sources import open_source

    seq = open_source(folder, SourceConfig(max_frames=n))
    if laps > 1:
        seq = dataclasses.replace(
            seq, timestamps_s=np.tile(seq.timestamps_s, laps),
            T_world_cam=np.tile(seq.T_world_cam, (laps, 1, 1)),
            source_indices=np.tile(seq.source_indices, laps), T_world_base=None)
    n *= laps
    t0 = time.perf_counter()
    res = fuse(seq, FusionConfig())
    dt = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"frames": n, "seconds": dt, "peak_rss_mb": peak_mb,
                      "voxels": len(res.points), "points": res.points_integrated,
                      "table_mb": res.peak_table_bytes / 1e6}))


def run_child(folder: Path, n: int, laps: int = 1) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", str(folder), str(n), str(laps)],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench"))
    ap.add_argument("--child", nargs=3)
    args = ap.parse_args()
    if args.child:
        fuse_child(args.child[0], int(args.child[1]), int(args.child[2]))
        return
    from ipmap.synth import write_demo_scene

    folder = args.workdir / f"garage_{args.frames}"
    if not (folder / "depth" / f"{args.frames - 1}.png").is_file():
        print(f"rendering {args.frames} frames into {folder} ...", flush=True)
        write_demo_scene(folder, seed=0, n_frames=args.frames)
    decode_only(folder, min(50, args.frames))  # warm the page cache
    n = args.frames
    ratios = []
    for rep in range(args.repeats):
        t_decode = decode_only(folder, n)
        full = run_child(folder, n)
        ratios.append(full["seconds"] / t_decode)
        if args.repeats > 1:
            print(f"run {rep + 1}: decode {t_decode:.2f} s, fuse {full['seconds']:.2f} s, "
                  f"ratio {ratios[-1]:.2f}", flush=True)
    quarter = run_child(folder, n // 4)
    laps = run_child(folder, n // 4, laps=4)
    t_reuse = decode_only(folder, n, reuse_buffer=True)
    print(f"decode PNGs only (OpenCV, 1 thread): {t_decode:.2f} s "
          f"({t_decode / n * 1e3:.2f} ms/frame)")
    print(f"fuse (decode + back-project + voxelise): {full['seconds']:.2f} s "
          f"({full['seconds'] / n * 1e3:.2f} ms/frame), {full['points'] / 1e6:.0f} M points -> "
          f"{full['voxels'] / 1e6:.2f} M voxels")
    print(f"ratio fuse / decode: {ratios[-1]:.2f}")
    print(f"  stricter: decoding into one reused image takes {t_reuse:.2f} s "
          f"({t_reuse / n * 1e3:.2f} ms/frame); fuse / that: {full['seconds'] / t_reuse:.2f}")
    if args.repeats > 1:
        print(f"median ratio over {args.repeats} runs: {statistics.median(ratios):.2f} "
              f"(min {min(ratios):.2f}, max {max(ratios):.2f})")
    print(f"peak RSS: {quarter['frames']} frames {quarter['peak_rss_mb']:.0f} MB, "
          f"{full['frames']} frames {full['peak_rss_mb']:.0f} MB "
          f"(voxel table {quarter['table_mb']:.0f} / {full['table_mb']:.0f} MB); "
          f"the first {quarter['frames']} frames 4 times over: {laps['peak_rss_mb']:.0f} MB "
          f"(table {laps['table_mb']:.0f} MB)")


if __name__ == "__main__":
    main()
