"""Fusion throughput and memory on the synthetic scene (640x360).

Prints, in one run: time to merely decode the PNGs with OpenCV (one thread), time to fuse the
same frames (two decode threads feeding the compiled integration pass), their ratio, the same
with one thread (the single-thread profile: decode and integrate in turn), ``ipmap fuse`` from
the command line including interpreter start-up and imports, both again with the numba kernels
instead of the C ones (``IPMAP_KERNELS=numba``: the measurement behind the choice), the
kernels' first-call cost (C: loading the library; numba: from a cold and a warm cache), and
peak RSS of fusion runs over 250 and 1000 frames (each in a fresh
process, so the peaks are comparable), and of the first 250 frames fused four times over:
1000 frames of one map, which must take no more memory than 250 of it. With ``--repeats N``
decoding and the fusion runs alternate N times and medians (with ranges) are printed: on a
shared machine single timings drift by 10 % or more. CPU seconds (user + system) are printed
next to the wall times: they are less disturbed by other processes.

    python bench/bench_fusion.py [--frames 1000] [--repeats 1] [--workdir /tmp/ipmap-bench]
                                 [--baseline DIR]

``--baseline DIR`` (another ipmap checkout) times its ``ipmap fuse`` too, alternately.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# As the ipmap command does (cli/__init__.py): no transparent huge pages for numpy's arrays,
# which made first builds 2-3x slower on the VMs measured; set before numpy is imported, and
# inherited by the child processes. An explicit NUMPY_MADVISE_HUGEPAGE wins.
os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
# and OpenBLAS with one thread, whose idle pool threads would spin on the second core
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2  # noqa: E402
from _rss import own_peak_rss_mb  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: The environment that makes ipmap fuse with its numba kernels instead of the C ones.
NUMBA_ENV = {**os.environ, "IPMAP_KERNELS": "numba"}


def cpu_seconds(who: int = resource.RUSAGE_SELF) -> float:
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def decode_only(folder: Path, n: int, reuse_buffer: bool = False) -> tuple[float, float]:
    """(wall, CPU) seconds to decode the first n PNGs with OpenCV. ``reuse_buffer``: into
    one preallocated image (OpenCV >= 4.10), the fastest plain decode; a fresh image per call
    costs page faults that the allocator only sometimes avoids."""
    dst = (
        cv2.imread(str(folder / "depth" / "0.png"), cv2.IMREAD_UNCHANGED) if reuse_buffer else None
    )
    c0, t0 = cpu_seconds(), time.perf_counter()
    for i in range(n):
        path = str(folder / "depth" / f"{i}.png")
        if dst is None:
            cv2.imread(path, cv2.IMREAD_UNCHANGED)
        else:
            cv2.imread(path, dst, cv2.IMREAD_UNCHANGED)
    return time.perf_counter() - t0, cpu_seconds() - c0


def fuse_child(folder: str, n: int, laps: int = 1, workers: int = 2) -> None:
    """Fuse the first n frames, ``laps`` times over (the same map seen again)."""
    import dataclasses

    import numpy as np

    from ipmap.config import FusionConfig, SourceConfig
    from ipmap.fusion.voxels import fuse
    from ipmap.sources import open_source

    seq = open_source(folder, SourceConfig(max_frames=n))
    t_first = time.perf_counter()
    fuse(seq.subset(np.arange(1)), FusionConfig(), workers=1)  # load (numba: or compile)
    t_first = time.perf_counter() - t_first
    from ipmap.fusion.voxels import _kernels

    kernels = "C" if _kernels().__name__.endswith("_ckernels") else "numba"
    if laps > 1:
        seq = dataclasses.replace(
            seq,
            timestamps_s=np.tile(seq.timestamps_s, laps),
            T_world_cam=np.tile(seq.T_world_cam, (laps, 1, 1)),
            source_indices=np.tile(seq.source_indices, laps),
            T_world_base=None,
        )
    n *= laps
    c0, t0 = cpu_seconds(), time.perf_counter()
    res = fuse(seq, FusionConfig(), workers=workers)
    dt, dc = time.perf_counter() - t0, cpu_seconds() - c0
    peak_mb = own_peak_rss_mb()
    print(
        json.dumps(
            {
                "frames": n,
                "seconds": dt,
                "cpu_seconds": dc,
                "peak_rss_mb": peak_mb,
                "first_call_s": t_first,
                "kernels": kernels,
                "voxels": len(res.points),
                "points": res.points_integrated,
                "table_mb": res.peak_table_bytes / 1e6,
            }
        )
    )


def noisy_copy(src: Path, dst: Path, n: int) -> Path:
    """``src`` with axial depth noise added to every frame (seeded), written once."""
    import shutil

    import numpy as np

    if (dst / "depth" / f"{n - 1}.png").is_file():
        return dst
    print(f"writing {n} noisy frames into {dst} ...", flush=True)
    (dst / "depth").mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        if f.is_file():
            shutil.copy2(f, dst / f.name)
    rng = np.random.default_rng(0)
    for i in range(n):
        mm = cv2.imread(str(src / "depth" / f"{i}.png"), cv2.IMREAD_UNCHANGED)
        z = mm.astype(np.float64) / 1000.0
        sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
        noisy = np.round((z + sigma * rng.standard_normal(z.shape)) * 1000.0)
        out = np.where(mm > 0, np.clip(noisy, 1, 65535), 0).astype(np.uint16)
        cv2.imwrite(str(dst / "depth" / f"{i}.png"), out)
    return dst


def run_child(
    folder: Path, n: int, laps: int = 1, workers: int = 2, env: dict | None = None
) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--child", str(folder), str(n), str(laps), str(workers)],
        check=True,
        capture_output=True,
        text=True,
        env=env,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def cli_fuse(folder: Path, n: int, out: Path, tree: Path = ROOT, env: dict | None = None) -> float:
    """Wall seconds of ``ipmap fuse`` from the command line (start-up included), with ipmap
    imported from ``tree``."""
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "cli.main",
            "fuse",
            str(folder),
            "-o",
            str(out),
            "--max-frames",
            str(n),
            "--overwrite",
        ],
        check=True,
        capture_output=True,
        cwd=tree,
        env={**(env or os.environ), "PYTHONPATH": str(tree)},
    )
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/ipmap-bench"))
    ap.add_argument(
        "--baseline",
        type=Path,
        help="another ipmap checkout: its `ipmap fuse` runs alternately with this "
        "one's, for a comparison within one run on a busy machine",
    )
    ap.add_argument(
        "--noisy",
        action="store_true",
        help="fuse a copy of the frames with depth noise as a structured-light sensor has it "
        "(sigma = 1.2 mm + 1.9 mm (z - 0.4 m)^2 / m^2, Nguyen et al. 2012): short runs of "
        "equal voxels, many more voxels",
    )
    ap.add_argument("--child", nargs=4)
    args = ap.parse_args()
    if args.child:
        fuse_child(args.child[0], int(args.child[1]), int(args.child[2]), int(args.child[3]))
        return
    from ipmap.sim.synth import write_demo_scene

    folder = args.workdir / f"garage_{args.frames}"
    if not (folder / "depth" / f"{args.frames - 1}.png").is_file():
        print(f"rendering {args.frames} frames into {folder} ...", flush=True)
        write_demo_scene(folder, seed=0, n_frames=args.frames)
    if args.noisy:
        folder = noisy_copy(folder, args.workdir / f"garage_{args.frames}_noisy", args.frames)
    decode_only(folder, min(50, args.frames))  # warm the page cache
    n = args.frames
    rows = []
    for rep in range(args.repeats):
        t_decode, c_decode = decode_only(folder, n)
        full = run_child(folder, n)
        nb = run_child(folder, n, env=NUMBA_ENV)
        one = run_child(folder, n, workers=1)
        cli_out = args.workdir / "bench_fusion_cli.ply"
        t_base = None
        if args.baseline and rep % 2:  # the two take turns going first
            t_base = cli_fuse(folder, n, cli_out, args.baseline.resolve())
        t_cli = cli_fuse(folder, n, cli_out)
        t_cli_nb = cli_fuse(folder, n, cli_out, env=NUMBA_ENV)
        if args.baseline and t_base is None:
            t_base = cli_fuse(folder, n, cli_out, args.baseline.resolve())
        rows.append(
            {
                "decode": t_decode,
                "decode_cpu": c_decode,
                "fuse": full["seconds"],
                "fuse_cpu": full["cpu_seconds"],
                "fuse_numba": nb["seconds"],
                "cli_numba": t_cli_nb,
                "one": one["seconds"],
                "one_cpu": one["cpu_seconds"],
                "cli": t_cli,
                "cli_base": t_base,
            }
        )
        r = rows[-1]
        print(
            f"run {rep + 1}: decode {t_decode:.2f} s, fuse {r['fuse']:.2f} s "
            f"(ratio {r['fuse'] / t_decode:.2f}), 1 thread {r['one']:.2f} s "
            f"({r['one'] / t_decode:.2f}), ipmap fuse CLI {t_cli:.2f} s "
            f"({t_cli / t_decode:.2f}); numba kernels: fuse {r['fuse_numba']:.2f} s, CLI "
            f"{t_cli_nb:.2f} s; CPU s: decode {c_decode:.2f}, fuse "
            f"{r['fuse_cpu']:.2f}, 1 thread {r['one_cpu']:.2f}",
            flush=True,
        )
    (args.workdir / "bench_fusion_cli.ply").unlink(missing_ok=True)
    quarter = run_child(folder, n // 4)
    laps = run_child(folder, n // 4, laps=4)
    with tempfile.TemporaryDirectory() as cache:
        env = {**NUMBA_ENV, "NUMBA_CACHE_DIR": cache}
        cold = run_child(folder, 2, env=env)["first_call_s"]
        warm = run_child(folder, 2, env=env)["first_call_s"]
    c_first = run_child(folder, 2)["first_call_s"]
    t_reuse, _ = decode_only(folder, n, reuse_buffer=True)

    def med(key: str, per: str | None = "decode") -> str:
        vals = [r[key] / r[per] if per else r[key] for r in rows]
        text = f"{statistics.median(vals):.2f}"
        return text + (f" (range {min(vals):.2f}-{max(vals):.2f})" if len(vals) > 1 else "")

    print(
        f"\n{n} frames, {full['points'] / 1e6:.0f} M points -> {full['voxels'] / 1e6:.2f} M "
        f"voxels; medians over {len(rows)} run(s); kernels: {full['kernels']}"
    )
    print(f"decode PNGs only (OpenCV, 1 thread): {med('decode', None)} s")
    print(f"fuse (2 decode threads + the integration pass) / decode: {med('fuse')}")
    print(f"fuse in 1 thread (decode, integrate in turn) / decode: {med('one')}")
    print(f"ipmap fuse from the command line (start-up, imports, PLY) / decode: {med('cli')}")
    print(
        f"  the same with the numba kernels: fuse / decode {med('fuse_numba')}, CLI / decode "
        f"{med('cli_numba')}; CLI C / numba {med('cli', 'cli_numba')}"
    )
    if args.baseline:
        print(
            f"  baseline {args.baseline}: / decode {med('cli_base')}; this / baseline "
            f"{med('cli', 'cli_base')}"
        )
    print(
        f"CPU time: fuse / decode {med('fuse_cpu', 'decode_cpu')}, 1 thread / decode "
        f"{med('one_cpu', 'decode_cpu')}"
    )
    print(
        f"  stricter: decoding into one reused image takes {t_reuse:.2f} s; fuse / that: "
        f"{rows[-1]['fuse'] / t_reuse:.2f}"
    )
    print(
        f"first call of the kernels: {full['kernels']} {c_first:.3f} s; numba (import, then "
        f"load or compile): cold cache {cold:.2f} s, warm cache {warm:.2f} s"
    )
    print(
        f"peak RSS: {quarter['frames']} frames {quarter['peak_rss_mb']:.0f} MB, "
        f"{full['frames']} frames {full['peak_rss_mb']:.0f} MB "
        f"(voxel table {quarter['table_mb']:.0f} / {full['table_mb']:.0f} MB); "
        f"the first {quarter['frames']} frames 4 times over: {laps['peak_rss_mb']:.0f} MB "
        f"(table {laps['table_mb']:.0f} MB)"
    )


if __name__ == "__main__":
    main()
