"""Where environment tasks run: this process, a pool of worker processes, or a Ray cluster.

Every backend takes the same :class:`~ipmap.project.tasks.EnvTask` list and calls back, in
the coordinating process, ``on_progress(env, stage, done, total, finished)`` and
``on_result(EnvResult)`` as work proceeds. A worker that dies (killed for memory, a crash in
native code) fails its own environment only.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from ipmap.errors import ConfigError, setting
from ipmap.project.tasks import FAILED, EnvResult, EnvTask, Report, run_environment

BACKENDS = ("local", "inline", "ray")
OnResult = Callable[[EnvResult], None]


def run_inline(tasks: list[EnvTask], on_progress: Report, on_result: OnResult) -> None:
    """One environment after another in this process (debugging; no isolation)."""
    for task in tasks:
        on_result(run_environment(task, on_progress))


def die_with_parent() -> None:
    """End this process when the process that started it dies (a killed ``ipmap build``
    must not leave workers writing): on Linux the kernel sends SIGKILL
    (``PR_SET_PDEATHSIG``); elsewhere a watchdog thread notices the new parent."""

    started_by = mp.parent_process()
    parent = started_by.pid if started_by is not None else os.getppid()
    if os.getppid() != parent:  # it died before this was called
        os._exit(1)
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(1, signal.SIGKILL, 0, 0, 0) == 0:  # 1: PR_SET_PDEATHSIG
                if os.getppid() != parent:  # the parent died before the call
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="ipmap-parent-watch").start()


def _worker(conn: Any) -> None:
    """Run the tasks the coordinator sends until it sends None. Each worker has its own pipe:
    a worker killed while writing can corrupt nothing but its own channel."""
    die_with_parent()

    def report(*event) -> None:
        conn.send(("progress", event))

    while (task := conn.recv()) is not None:
        conn.send(("result", run_environment(task, report)))


def _died(name: str, exitcode: int | None, seconds: float) -> EnvResult:
    why = (
        f"worker process killed by signal {-exitcode}"
        + (" (out of memory?)" if exitcode == -9 else "")
        if exitcode is not None and exitcode < 0
        else f"worker process exited ({exitcode})"
    )
    return EnvResult(name, FAILED, seconds, error=why)


def run_local(tasks: list[EnvTask], on_progress: Report, on_result: OnResult, jobs: int) -> None:
    """``jobs`` worker processes (spawned: nothing inherited), each given one environment at
    a time. A worker that dies fails the environment it was on, and a new one takes its
    place."""
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    pending = list(reversed(tasks))
    workers: dict[Any, tuple[Any, tuple[str, float] | None]] = {}  # conn -> (process, task)

    def give_work(conn: Any, proc: Any) -> None:
        if pending:
            task = pending.pop()
            conn.send(task)
            workers[conn] = (proc, (task.spec.name, time.perf_counter()))
        else:
            conn.send(None)
            proc.join()
            conn.close()
            del workers[conn]

    def start() -> None:
        ours, theirs = ctx.Pipe()
        proc = ctx.Process(target=_worker, args=(theirs,), daemon=True, name="ipmap-worker")
        proc.start()
        theirs.close()
        workers[ours] = (proc, None)
        give_work(ours, proc)

    def lost(conn: Any) -> None:
        proc, current = workers.pop(conn)
        conn.close()
        proc.join()
        if current is not None:
            name, t0 = current
            on_result(_died(name, proc.exitcode, time.perf_counter() - t0))
        if pending:
            start()

    try:
        for _ in range(min(jobs, len(tasks))):
            start()
        while workers:
            ready: list[Any] = wait(list(workers), timeout=0.5)
            for conn in ready:
                try:
                    kind, payload = conn.recv()
                except (EOFError, OSError, pickle.UnpicklingError):
                    lost(conn)
                    continue
                if kind == "progress":
                    on_progress(*payload)
                else:
                    on_result(payload)
                    give_work(conn, workers[conn][0])
    finally:
        for conn, (proc, _) in workers.items():
            proc.terminate()
            proc.join()
            conn.close()


def run_ray(
    tasks: list[EnvTask],
    on_progress: Report,
    on_result: OnResult,
    jobs: int,
    address: str | None = None,
) -> None:
    """Each environment as a Ray task (one CPU each). Without ``address`` a local Ray
    instance with ``jobs`` CPUs is started (and stopped after); with one, the tasks go to
    that cluster, whose nodes need ipmap installed and the project's paths on a shared
    file system."""
    try:
        import ray
        from ray.util.queue import Queue
    except ImportError:
        raise ConfigError("the ray backend needs Ray: pip install 'ipmap[ray]'") from None
    started = not ray.is_initialized()
    if started:
        import logging

        kwargs: dict = {"address": address} if address else {"num_cpus": jobs}
        try:
            ray.init(
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.WARNING,
                **kwargs,
            )
        except Exception as exc:  # Ray raises many types for a cluster it cannot reach
            msg = str(exc).strip().splitlines()
            raise ConfigError(
                f"ray: cannot connect to {address or 'a local instance'}: "
                f"{msg[0] if msg else exc.__class__.__name__}"
            ) from None
    try:
        events = Queue()
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        refs = {remote.remote(t, events): (t.spec.name, time.perf_counter()) for t in tasks}

        def drain() -> None:
            while True:
                try:
                    batch = events.get_nowait_batch(max(1, events.qsize()))
                except Exception:  # ray.util.queue.Empty: nothing waiting
                    return
                if not batch:
                    return
                for event in batch:
                    on_progress(*event)

        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=0.2)
            drain()
            for ref in ready:
                name, t0 = refs.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # the worker died: only its environment fails
                    msg = str(exc).strip().splitlines()
                    result = EnvResult(
                        name,
                        FAILED,
                        time.perf_counter() - t0,
                        error=f"ray task failed: {msg[0] if msg else exc}",
                    )
                on_result(result)
        drain()
    finally:
        if started:
            ray.shutdown()


def _ray_task(task: EnvTask, events) -> EnvResult:
    def report(*event) -> None:
        events.put(event)

    return run_environment(task, report)


def run_tasks(
    tasks: list[EnvTask],
    backend: str,
    jobs: int,
    on_progress: Report,
    on_result: OnResult,
    address: str | None = None,
) -> None:
    if backend not in BACKENDS:
        raise ConfigError(f"unknown backend {backend!r} (choose from {', '.join(BACKENDS)})")
    if jobs < 1:
        raise ConfigError(f"jobs must be >= 1, got {jobs}")
    if address and backend != "ray":
        raise ConfigError(f"{setting('address')} is for the ray backend")
    if not tasks:
        return
    if backend == "inline":
        run_inline(tasks, on_progress, on_result)
    elif backend == "local":
        run_local(tasks, on_progress, on_result, min(jobs, len(tasks)))
    else:
        run_ray(tasks, on_progress, on_result, jobs, address)


__all__ = ["BACKENDS", "die_with_parent", "run_inline", "run_local", "run_ray", "run_tasks"]
