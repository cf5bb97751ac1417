"""ipmap's command line: a thin click layer over the library's config objects."""

import os
import sys
import types

# numpy asks the kernel for transparent huge pages for every array of 4 MB or more. A short
# process that fills fresh arrays once pays for them: on the 2-core VMs measured, a map build's
# first 3-D ESDF took 1.4-2.3 s instead of 0.44 s and noisy fusion 5.2 s instead of 4.4 s, and
# no command got faster with them. Set before numpy is imported (it reads the variable then);
# an explicit NUMPY_MADVISE_HUGEPAGE in the environment wins. The library leaves it alone.
os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")
try:  # numpy's import would fail on anything else, with a traceback
    int(os.environ["NUMPY_MADVISE_HUGEPAGE"])
except ValueError:
    sys.stderr.write(
        f"error: NUMPY_MADVISE_HUGEPAGE={os.environ['NUMPY_MADVISE_HUGEPAGE']!r}: use 0 or 1\n"
    )
    raise SystemExit(2) from None
# OpenBLAS (numpy's and scipy's each) starts a thread per core, and after any call those
# threads spin for a while waiting for more: during the start-up imports alone they burned
# 0.2-0.3 s of the second core (CPU time 1.9x wall time), the core that ipmap's own threads
# (decoding, kernels, background writes) need. ipmap's matrix products are tiny (poses, 3x3
# rotations); its heavy work is in its C kernels. An explicit OPENBLAS_NUM_THREADS wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _abort_start_up(signum, frame) -> None:
    """Ctrl-C before the command runs: nothing has been written yet, so the process ends at
    once, as click's own handler would put it, instead of a traceback from the imports."""
    sys.stderr.write("Aborted!\n")
    sys.stderr.flush()
    os._exit(1)


def _guard_start_up() -> None:
    """Ctrl-C during the start-up imports of the ``ipmap`` command (0.1-0.3 s) printed a
    traceback of whatever module was loading; :func:`cli.main.main` hands Ctrl-C back to
    Python (and so to click and to ipmap's clean-up) before the command runs. Only in the
    command's own process: the console script, or ``python -m cli.main``."""
    import signal
    import threading

    command = os.path.basename(sys.argv[0]) in ("ipmap", "ipmap.exe") or sys.argv[0] == "-m"
    if (
        command
        and threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    ):
        signal.signal(signal.SIGINT, _abort_start_up)


_guard_start_up()


class _LazySubmodules:
    """Loads some modules only when first used.

    scipy's array-API layer, imported with ``scipy.ndimage``, runs ``from numpy import *``,
    which imports every lazy numpy submodule, and ``scipy.ndimage`` imports ``scipy.special``
    for its spline filters. ``numpy.f2py`` (which brings charset_normalizer), ``numpy.testing``,
    ``numpy.polynomial`` and ``scipy.special`` took 0.1-0.13 s of every map build's start-up,
    a fifth of the time to decode 300 depth images, and the map build uses none of them
    (``numpy.ma`` it does: ``np.unique`` asks it). Here they become modules that load on
    their first attribute access (:class:`_LazyModule`), so anything that does use them still
    works. Not ``importlib.util.LazyLoader``: before Python 3.12 its first load is not
    thread-safe (a probe found ``scipy.special.gamma`` missing when two threads used it at once).
    """

    names = frozenset({"numpy.f2py", "numpy.testing", "numpy.polynomial", "scipy.special"})

    def find_spec(self, name, path, target=None):
        if name == _ScipyDocNotes.module:
            return _ScipyDocNotes.spec(self, name, path, target)
        if name not in self.names:
            return None
        spec = _next_spec(self, name, path, target)
        if spec is not None and spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = _LazyLoader(spec.loader)
        return spec


def _next_spec(me, name, path, target):
    """The spec the finders after ``me`` give ``name``, as the import system would find it."""
    for finder in sys.meta_path:
        if finder is me or not hasattr(finder, "find_spec"):
            continue
        spec = finder.find_spec(name, path, target)
        if spec is not None:
            return spec
    return None


class _ScipyDocNotes:
    """Leaves scipy's functions their own docstrings.

    From scipy 1.16 on, ``scipy.ndimage``'s import appends an array-API support table to the
    docstring of each of its 80 functions, parsing and re-rendering every docstring with
    numpydoc's ``FunctionDoc``: 0.04 s of every map build's serial start-up (measured with
    ``-X importtime``), for text the ``ipmap`` command never shows. In the versions checked
    (1.16, 1.17) the decorator doing it, ``xp_capabilities``, records the function's
    capabilities and then rewrites its docstring; here it records them as before and keeps
    the docstring. Only in the ``ipmap`` command's own process (this package), not in the
    library; any other scipy version is left as it is.
    """

    module = "scipy._lib._array_api"
    versions = ((1, 16), (1, 17))

    @classmethod
    def spec(cls, me, name, path, target):
        spec = _next_spec(me, name, path, target)
        scipy = sys.modules.get("scipy")
        try:
            version = tuple(int(v) for v in scipy.__version__.split(".")[:2])  # type: ignore[union-attr]
        except (AttributeError, ValueError):
            return spec
        if spec is None or version not in cls.versions or not hasattr(spec.loader, "exec_module"):
            return spec
        spec.loader = _KeepDocsLoader(spec.loader)
        return spec


class _KeptDoc:
    """Stands in for numpydoc's ``FunctionDoc`` in ``xp_capabilities``: its sections take
    the note, and its text is the function's docstring as it was (after the signature line
    the decorator strips)."""

    def __init__(self, func) -> None:
        self._doc = func.__doc__ or ""
        self._sections: dict = {}

    def __getitem__(self, key):
        return self._sections.setdefault(key, [])

    def __str__(self) -> str:
        return "\n" + self._doc


class _WrappingLoader:
    """A loader standing in for a module's own: creates the module as that one would; the
    subclass decides how it is executed."""

    def __init__(self, loader) -> None:
        self.loader = loader

    def create_module(self, spec):
        return self.loader.create_module(spec)


class _KeepDocsLoader(_WrappingLoader):
    def exec_module(self, module) -> None:
        module.__spec__.loader = module.__loader__ = self.loader
        self.loader.exec_module(module)
        if "FunctionDoc" in module.__dict__ and "xp_capabilities" in module.__dict__:
            module.FunctionDoc = _KeptDoc


_LAZY = "__ipmap_lazy__"


class _LazyLoader(_WrappingLoader):
    """Leaves the module's execution to its first attribute access."""

    def exec_module(self, module) -> None:
        import threading

        module.__spec__.loader = module.__loader__ = self.loader
        module.__dict__[_LAZY] = {"loader": self.loader, "lock": threading.RLock(), "busy": False}
        module.__class__ = _LazyModule


class _LazyModule(types.ModuleType):
    """A module not executed yet: the first attribute access executes it, under a lock that
    other threads wait on (the executing thread itself sees the module as it fills, as in any
    import), then it becomes a plain module."""

    def __getattribute__(self, name):
        d = object.__getattribute__(self, "__dict__")
        state = d.get(_LAZY)
        if state is not None:
            with state["lock"]:
                if _LAZY in d and not state["busy"]:
                    state["busy"] = True
                    try:
                        state["loader"].exec_module(self)
                    finally:
                        state["busy"] = False
                    d.pop(_LAZY, None)
                    object.__setattr__(self, "__class__", types.ModuleType)
        return object.__getattribute__(self, name)


if not any(isinstance(f, _LazySubmodules) for f in sys.meta_path):
    sys.meta_path.insert(0, _LazySubmodules())
