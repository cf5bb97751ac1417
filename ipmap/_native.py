"""Loading ipmap's compiled C kernels (plain C libraries built when ipmap is installed) and
checking arrays before their pointers reach C.

Three libraries, each the twin of numba kernels that give the same results bit for bit:
``ipmap.fusion._cfusion`` (depth integration), ``ipmap.maps._cmaps`` (terrain analysis and the
exact distance transforms) and ``ipmap.formats._ctext`` (text maps); and a fourth with no
twin, ``ipmap.formats._cpng`` (16-bit PNG rows: without it OpenCV decodes every image). They
load with ctypes in about a millisecond, where numba's import and cache loading take 0.3-0.5 s
per process and about 100 MB. ctypes releases the GIL for each call. A library that was not
built (no C compiler at install time) is None here, and numba's kernels run instead.

``IPMAP_KERNELS`` picks: ``auto`` (C where built, else numba; the default), ``c`` (C, or a
one-line error where a library is missing) or ``numba``. ``IPMAP_FUSION_KERNELS`` (0.5.0's
name) still sets the fusion kernels' choice on its own.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from ipmap.errors import ConfigError

KERNELS_ENV = "IPMAP_KERNELS"
CHOICES = ("auto", "c", "numba")

P = ctypes.c_void_p
I64 = ctypes.c_int64
F64 = ctypes.c_double

_loaded: dict[str, Any] = {}


def kernel_choice(env: str = KERNELS_ENV) -> str:
    """``auto``, ``c`` or ``numba`` from the environment variable ``env`` (empty: auto)."""
    choice = os.environ.get(env, "auto").strip().lower() or "auto"
    if choice not in CHOICES:
        raise ConfigError(f"{env}={choice!r}: use auto, c or numba")
    return choice


def load_library(module: str, signatures: dict[str, tuple[Any, list[Any]]]) -> Any:
    """The ctypes library of the compiled extension ``module`` with ``signatures`` (name:
    (restype, argtypes)) set, or None where it was not built or cannot be loaded."""
    if module in _loaded:
        return _loaded[module]
    lib = None
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin and spec.has_location:
        try:
            lib = ctypes.CDLL(spec.origin)
            for name, (restype, argtypes) in signatures.items():
                fn = getattr(lib, name)
                fn.restype, fn.argtypes = restype, argtypes
        except (OSError, AttributeError):
            lib = None
    _loaded[module] = lib
    return lib


def use_c(load: Callable[[], bool], what: str, env: str = KERNELS_ENV) -> bool:
    """Whether to run the C kernels for ``what`` (e.g. "map kernels") as the environment
    chooses; ``load`` loads their library (False: not built). ``c`` with no library is a
    ConfigError."""
    choice = kernel_choice(env)
    if choice == "numba":
        return False
    if load():
        return True
    if choice == "c":
        raise ConfigError(
            f"{env}=c, but ipmap's C {what} were not built when it was installed (no C "
            "compiler?): reinstall ipmap with one, or use numba"
        )
    return False


def ptr(
    a: np.ndarray,
    dtype: Any,
    what: str,
    ndim: int | None = None,
    cols: int | None = None,
    written: bool = False,
    shape: tuple[int, ...] | None = None,
) -> int:
    """The data pointer of ``a`` once it is a C-contiguous ``dtype`` array (of ``ndim``
    dimensions, ``cols`` columns, ``shape``; writable where the kernel writes to it)."""
    if (
        not isinstance(a, np.ndarray)
        or a.dtype != dtype
        or not a.flags.c_contiguous
        or not a.flags.aligned
    ):
        raise TypeError(f"{what}: an aligned, C-contiguous {np.dtype(dtype)} array is needed")
    if written and not a.flags.writeable:
        raise ValueError(f"{what}: the array is read-only, and the kernel writes to it")
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{what}: {ndim}-D array expected, got {a.ndim}-D")
    if cols is not None and a.shape[-1] != cols:
        raise ValueError(f"{what}: {cols} columns expected, got {a.shape[-1]}")
    if shape is not None and a.shape != shape:
        raise ValueError(f"{what}: shape {shape} expected, got {a.shape}")
    return a.ctypes.data


def int64(value: Any, what: str, lo: int = -(2**63), hi: int = 2**63 - 1) -> int:
    """``value`` as a Python int within [lo, hi] (ctypes would wrap a larger one silently)."""
    v = int(value)
    if not lo <= v <= hi:
        raise ValueError(f"{what}: {v} is out of range [{lo}, {hi}]")
    return v


def array(a: Any, what: str, ndim: int | None = None) -> np.ndarray:
    """``a`` itself when it is a numpy array (of ``ndim`` dimensions), else a TypeError naming
    it: the wrappers read shapes before they check the rest."""
    if not isinstance(a, np.ndarray):
        raise TypeError(f"{what}: a numpy array is needed, got {type(a).__name__}")
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{what}: {ndim}-D array expected, got {a.ndim}-D")
    return a


#: 0.5.0's name for the fusion kernels' choice alone; where set, it wins over IPMAP_KERNELS.
FUSION_KERNELS_ENV = "IPMAP_FUSION_KERNELS"


def fusion_kernels_env() -> str:
    """The variable that chooses the fusion kernels: ``IPMAP_FUSION_KERNELS`` where it is set,
    else ``IPMAP_KERNELS``."""
    return FUSION_KERNELS_ENV if os.environ.get(FUSION_KERNELS_ENV, "").strip() else KERNELS_ENV


def check_kernels() -> None:
    """Refuse a bad ``IPMAP_KERNELS`` (or ``IPMAP_FUSION_KERNELS``), or ``c`` where a C library
    was not built, before any work starts (each stage would refuse it only when it begins)."""
    from ipmap.formats import _ckernels as text
    from ipmap.formats import png16
    from ipmap.fusion import _ckernels as fusion
    from ipmap.maps import _ckernels as maps

    use_c(fusion.load, "fusion kernels", fusion_kernels_env())
    use_c(maps.load, "map kernels")
    use_c(text.load, "text-map kernels")
    use_c(png16.load, "PNG kernels")


def in_background(fn: Callable[..., Any], *args: Any, name: str) -> Future:
    """``fn(*args)`` on a thread of its own, named ``name``; its Future (the thread ends with
    the job: nothing to shut down)."""
    pool = ThreadPoolExecutor(1, thread_name_prefix=name)
    try:
        return pool.submit(fn, *args)
    finally:
        pool.shutdown(wait=False)


def worker_count() -> int:
    """CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def pieces(start: int, stop: int, parallel: bool) -> list[tuple[int, int]]:
    """[a, b) pieces of range(start, stop): one for serial work, else a few per CPU (so that
    an uneven piece does not keep the others waiting)."""
    n = stop - start
    count = min(n, 4 * worker_count()) if parallel else 1
    bounds = np.linspace(start, stop, max(count, 1) + 1).astype(np.int64)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


class _PieceCall:
    """One run_pieces call: its pieces, claimed one at a time by the calling thread and by any
    helper that joins in. A helper runs pieces only while counted in ``active`` (both under
    the lock), and the caller closes the call and waits for ``active`` to reach 0 before it
    returns or raises, so no piece runs once the call is over."""

    def __init__(self, fn: Callable[[int, int], Any], parts: list[tuple[int, int]]) -> None:
        self.fn, self.parts = fn, parts
        self.results: list[Any] = [None] * len(parts)
        self.errors: list[BaseException] = []
        self.todo = iter(range(len(parts)))
        self.closed = False
        self.active = 0
        self.cond = threading.Condition(threading.Lock())

    def join_in(self) -> None:
        """Run pieces until none is left (a helper thread)."""
        with self.cond:
            if self.closed:
                return
            self.active += 1
        try:
            self.work()
        finally:
            with self.cond:
                self.active -= 1
                self.cond.notify_all()

    def work(self) -> None:
        while True:
            with self.cond:
                k = None if self.errors or self.closed else next(self.todo, None)
            if k is None:
                return
            try:
                self.results[k] = self.fn(*self.parts[k])
            except BaseException as exc:  # handed to the calling thread
                with self.cond:
                    self.errors.append(exc)
                return

    def close(self) -> None:
        """No piece starts any more; returns once every helper has left (a Ctrl-C while
        waiting is held back: the helpers' C calls use the caller's arrays)."""
        interrupted = None
        while True:
            try:
                with self.cond:
                    self.closed = True
                    while self.active:
                        self.cond.wait()
                break
            except BaseException as exc:
                interrupted = interrupted or exc
        if interrupted is not None:
            raise interrupted


class _Helpers:
    """worker_count() - 1 daemon threads, started once per process, that join the run_pieces
    calls handed to them."""

    def __init__(self) -> None:
        self.queue: queue.SimpleQueue[_PieceCall] = queue.SimpleQueue()
        self.count = 0
        self.lock = threading.Lock()

    def hand(self, call: _PieceCall, n: int) -> None:
        with self.lock:
            while self.count < n:
                self.count += 1
                threading.Thread(target=self._serve, name="ipmap-piece", daemon=True).start()
        for _ in range(n):
            self.queue.put(call)

    def _serve(self) -> None:
        while True:
            self.queue.get().join_in()


_helpers = _Helpers()


def _forget_helpers() -> None:
    global _helpers
    _helpers = _Helpers()  # a forked child has none of its parent's threads


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_helpers)


def run_pieces(fn: Callable[[int, int], Any], parts: list[tuple[int, int]]) -> list:
    """``fn(a, b)`` for every piece, on up to one thread per CPU (this one among them) where
    there are several (each piece's C call releases the GIL and writes only its own part of
    the output); the results in the order of ``parts``.

    The pieces get raw pointers, not the arrays, so no piece may run once this returns or
    raises, a KeyboardInterrupt included: the helper threads are started once per process
    (not per call) and each call waits for its helpers to leave (:class:`_PieceCall`). A probe
    found the thread pool used before unsafe: Ctrl-C while it started a thread left one it
    never joined, in C on arrays the caller had freed. After an error no further piece starts.
    """
    if len(parts) <= 1:
        return [fn(*p) for p in parts]
    call = _PieceCall(fn, parts)
    try:
        _helpers.hand(call, min(len(parts), worker_count()) - 1)
        call.work()
    finally:
        call.close()
    if call.errors:
        raise call.errors[0]
    return call.results
