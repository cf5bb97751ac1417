"""Peak memory as the benchmarks report it."""

from __future__ import annotations

import resource


def own_peak_rss_mb() -> float:
    """This process's peak resident memory since it started (MB): the kernel's high-water
    mark of its own address space. Not ``ru_maxrss``: Linux carries that across fork and exec,
    so a benchmark's child reports at least its parent's memory at the fork (bench_fusion's
    fusion runs all reported the parent's 172 MB, 250 frames as 1000)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def own_rss_mb() -> float:
    """This process's resident memory now (MB), or 0 where /proc is not there."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0
