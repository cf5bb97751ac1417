"""Bag reading throughput: open (index pass) + decode + pose lookup, against PNG decoding.

In one run, for the three shared 3DMatch recordings (5 frames each, opened and read
``--repeat`` times) and for larger recordings written here from the same real PNGs
(``--frames`` images, TF at twice the image rate) in each storage format, it prints frames/s
of ipmap's bag source next to frames/s of decoding the same PNG files with OpenCV.

    python bench/bench_bags.py [--frames 300] [--repeat 20] [--workdir /tmp/ipmap-bench-bags]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"


def png_fps(files: list[Path]) -> float:
    t0 = time.perf_counter()
    for f in files:
        cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    return len(files) / (time.perf_counter() - t0)


def bag_fps(path: Path, repeat: int = 1) -> tuple[float, float, int]:
    """(frames/s overall, seconds spent opening per pass, frames per pass)."""
    from ipmap.sources import open_source

    t_open = 0.0
    n = 0
    t0 = time.perf_counter()
    for _ in range(repeat):
        t1 = time.perf_counter()
        seq = open_source(path)
        t_open += time.perf_counter() - t1
        for _ in seq.iter_depth():
            n += 1
    return n / (time.perf_counter() - t0), t_open / repeat, n // repeat


def write_large(work: Path, frames: int) -> dict[str, Path]:
    from tests.support.bags import BagWriter

    truth = json.loads((DATA / "bags_3dmatch" / "truth.json").read_text())
    src = DATA / "bags_3dmatch" / truth["source_dir"]
    pngs = [cv2.imread(str(src / f["depth_png"]), cv2.IMREAD_UNCHANGED) for f in truth["frames"]]
    T_bc = np.array(truth["extrinsic_camera_to_base"])
    K = np.array(truth["K"])
    out = {}
    for kind, depth in (("ros1", "16UC1"), ("mcap", "compressed"), ("sqlite3", "32FC1")):
        path = work / (f"large_{kind}.bag" if kind == "ros1" else f"large_{kind}")
        with BagWriter(path, kind) as w:
            t0 = 1_700_000_000_000_000_000
            w.tf(t0 - 10**8, [("base_link", "cam", T_bc)], static=True)
            for i in range(frames):
                s = t0 + i * 100_000_000
                T = np.eye(4)
                T[0, 3] = 0.05 * i
                for k in (0, 1):
                    T2 = T.copy()
                    T2[0, 3] += 0.025 * k
                    w.tf(s + k * 50_000_000, [("odom", "base_link", T2)])
                w.camera_info(
                    "/camera_info", s, 640, 480, K[0, 0], K[1, 1], K[0, 2], K[1, 2], "cam"
                )
                d = pngs[i % len(pngs)].copy()
                d[d == 65535] = 0
                if depth == "16UC1":
                    w.image("/depth", s, d, "16UC1", "cam")
                elif depth == "compressed":
                    w.compressed_depth("/depth/compressedDepth", s, d, "cam")
                else:
                    f = d.astype(np.float32) / 1000
                    f[d == 0] = np.nan
                    w.image("/depth", s, f, "32FC1", "cam")
        out[kind] = path
    # The same images as an iPlanner-style PNG folder.
    folder = work / "pngs"
    folder.mkdir(exist_ok=True)
    for i in range(frames):
        d = pngs[i % len(pngs)].copy()
        d[d == 65535] = 0
        cv2.imwrite(str(folder / f"{i}.png"), d)
    out["pngs"] = folder
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench-bags"))
    args = ap.parse_args()
    if not (DATA / "bags_3dmatch").is_dir():
        sys.exit(f"needs {DATA / 'bags_3dmatch'}")
    shutil.rmtree(args.workdir, ignore_errors=True)
    args.workdir.mkdir(parents=True)

    truth = json.loads((DATA / "bags_3dmatch" / "truth.json").read_text())
    src = DATA / "bags_3dmatch" / truth["source_dir"]
    files = [src / f["depth_png"] for f in truth["frames"]] * args.repeat
    ref = png_fps(files)
    print(f"shared recordings (5 frames, x{args.repeat}); PNG decode {ref:.0f} frames/s")
    print(f"  {'recording':<22} {'frames/s':>9} {'open s':>8} {'vs PNG':>7}")
    for name in ("ros1_raw.bag", "ros2_compressed.mcap", "ros2_float.db3"):
        fps, t_open, _ = bag_fps(DATA / "bags_3dmatch" / name, args.repeat)
        print(f"  {name:<22} {fps:9.0f} {t_open:8.3f} {fps / ref:7.2f}")

    paths = write_large(args.workdir, args.frames)
    ref = png_fps(sorted(paths["pngs"].glob("*.png")))
    print(
        f"written recordings ({args.frames} frames 640x480, TF 20 Hz); "
        f"PNG decode {ref:.0f} frames/s"
    )
    print(f"  {'recording':<22} {'frames/s':>9} {'open s':>8} {'vs PNG':>7}")
    for kind in ("ros1", "mcap", "sqlite3"):
        fps, t_open, n = bag_fps(paths[kind])
        assert n == args.frames, n
        print(f"  {paths[kind].name:<22} {fps:9.0f} {t_open:8.3f} {fps / ref:7.2f}")


if __name__ == "__main__":
    main()
