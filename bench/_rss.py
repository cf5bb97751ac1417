"""Memory as the benchmarks report it."""

from __future__ import annotations

import resource


def _status_mb(field: str) -> float | None:
    """A memory line of /proc/self/status (MB), or None where there is none."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def own_peak_rss_mb() -> float:
    """This process's peak resident memory since it started (MB): the kernel's high-water
    mark of its own address space. Not ``ru_maxrss``: Linux carries that across fork and exec,
    so a benchmark's child reports at least its parent's memory at the fork (bench_fusion's
    fusion runs all reported the parent's 172 MB, 250 frames as 1000)."""
    peak = _status_mb("VmHWM")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def own_rss_mb() -> float:
    """This process's resident memory now (MB), or 0 where /proc is not there."""
    return _status_mb("VmRSS") or 0.0
