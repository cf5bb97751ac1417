from __future__ import annotations

import json

from tests.support import run_cli


def test_demo_runs_end_to_end(tmp_path):
    r = run_cli("demo", "-o", tmp_path / "d", "--frames", "12")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "d" / "cloud.ply").is_file()
    assert (tmp_path / "d" / "scene" / "depth" / "11.png").is_file()
    # A second run into its own folder replaces its own outputs (make demo twice works).
    r = run_cli("demo", "-o", tmp_path / "d", "--frames", "12")
    assert r.exit_code == 0, r.output


def test_info_json_for_source(demo_scene):
    r = run_cli("info", demo_scene, "--json")
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["kind"] == "iplanner" and info["frames"] == 40
    assert info["image_size"] == "640x360"
    assert 30 < info["trajectory_length_m"] < 40
    assert info["depth_range_m"][0] > 0.2


def test_version():
    r = run_cli("--version")
    assert "ipmap" in r.output


def test_commands_run_without_numpy_huge_pages_unless_told(tmp_path):
    """The command line turns numpy's huge-page advice off (cli/__init__.py), and an explicit
    NUMPY_MADVISE_HUGEPAGE still wins."""
    import os
    import subprocess
    import sys

    code = (
        "import ipmap.cli.main, numpy;"
        "from numpy._core import multiarray as m; print(m._get_madvise_hugepage())"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    for setting, expected in ((None, "False"), ("1", "True")):
        if setting is not None:
            env["NUMPY_MADVISE_HUGEPAGE"] = setting
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
        )
        assert out.stdout.strip() == expected


def test_commands_keep_openblas_to_one_thread_unless_told():
    """The command line starts numpy's and scipy's OpenBLAS with one thread (its idle threads
    spin on the cores ipmap's own threads need); an explicit OPENBLAS_NUM_THREADS wins."""
    import os
    import subprocess
    import sys

    code = (
        "import ipmap.cli.main, numpy, scipy.ndimage, os;"
        "print(os.environ['OPENBLAS_NUM_THREADS'], len(os.listdir('/proc/self/task')))"
    )
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    for setting in (None, "3"):
        if setting is not None:
            env["OPENBLAS_NUM_THREADS"] = setting
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
        )
        value, threads = out.stdout.split()
        assert value == (setting or "1")
        if setting is None and os.path.isdir("/proc/self/task"):
            assert threads == "1"  # no OpenBLAS pool threads


def test_modules_no_map_build_uses_load_only_when_used():
    """scipy.ndimage's import runs ``from numpy import *`` and imports scipy.special; under the
    command line those modules (0.1-0.15 s) load only when used, and then work."""
    import subprocess
    import sys

    from cli import _LazySubmodules

    code = (
        "import ipmap.cli.main, scipy.ndimage, sys, numpy as np;"
        f"names = {sorted(_LazySubmodules.names)!r};"
        "lazy = {type(sys.modules[m]).__name__ for m in names};"
        "np.testing.assert_equal(1, 1);"
        "from numpy.f2py import crackfortran;"
        "from scipy import special;"
        "assert special.gammaln(5.0) > 3.17 and np.ma.masked_array([1, 2], [0, 1]).sum() == 1;"
        "assert np.polynomial.Polynomial([1, 2])(2) == 5;"
        "print(*lazy, callable(np.f2py.run_main), type(sys.modules['scipy.special']).__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["_LazyModule", "True", "module"]


def test_scipy_functions_keep_their_docstrings_under_the_command_line():
    """Under the command line scipy.ndimage's import does not rewrite its functions'
    docstrings (0.04 s of start-up); it still records their array-API capabilities, and the
    functions are scipy's own. Outside it (the library) scipy is left as it is."""
    import subprocess
    import sys

    import scipy

    from cli import _ScipyDocNotes

    code = (
        "import sys\n"
        "if sys.argv[1] == 'cli': import ipmap.cli\n"
        "import numpy as np, scipy.ndimage as nd, scipy._lib._array_api as A\n"
        "f = nd.gaussian_filter\n"
        "print(A.FunctionDoc.__name__, f in A.xp_capabilities_table,"
        " 'Array API Standard Support' in f.__doc__, f.__doc__.startswith('Multidimensional'),"
        " float(f(np.eye(3), 1.0).sum().round(6)))\n"
    )
    runs = {
        where: subprocess.run(
            [sys.executable, "-c", code, where], capture_output=True, text=True, check=True
        ).stdout.split()
        for where in ("cli", "library")
    }
    version = tuple(int(v) for v in scipy.__version__.split(".")[:2])
    if version not in _ScipyDocNotes.versions:
        assert runs["cli"] == runs["library"]  # left as it is
        return
    assert runs["cli"] == ["_KeptDoc", "True", "False", "True", "3.0"]
    assert runs["library"] == ["FunctionDoc", "True", "True", "True", "3.0"]


def test_ctrl_c_during_the_commands_start_up_is_one_line():
    """Found by a probe: Ctrl-C in the first 0.1 s of ``ipmap`` printed the traceback of the
    module being imported. In the command's process a Ctrl-C before the command runs ends it
    with click's "Aborted!" (nothing is written by then); a library import, and the command
    once it runs, keep Python's own Ctrl-C (KeyboardInterrupt, which ipmap's clean-up uses)."""
    import subprocess
    import sys

    def run(argv0: str, then: str) -> subprocess.CompletedProcess:
        code = (
            f"import sys, os, signal; sys.argv[0] = {argv0!r}\n"
            "import cli\n"
            f"{then}\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "print('survived', flush=True)\n"
        )
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)

    out = run("/usr/bin/ipmap", "import cli.main")  # still importing: the guard
    assert (out.returncode, out.stderr, out.stdout) == (1, "Aborted!\n", "")
    out = run("/tmp/script.py", "import cli.main")  # not the command: Python's own
    assert out.returncode != 0 and "KeyboardInterrupt" in out.stderr
    # the command itself runs with Python's handler again
    then = (
        "import cli.main, click\n"
        "cli.main.cli.add_command(click.Command('probe', callback=lambda: print("
        "signal.getsignal(signal.SIGINT) is signal.default_int_handler)))\n"
        "sys.argv[1:] = ['probe']\n"
        "cli.main.main()"
    )
    out = run("/usr/bin/ipmap", then)
    assert out.stdout.split()[0] == "True", out.stdout + out.stderr


def test_lazy_modules_load_once_when_two_threads_use_them_at_once():
    """Found by a probe: with importlib's LazyLoader (Python 3.11) a second thread saw the
    module half executed (``scipy.special`` without ``gamma``, every time)."""
    import subprocess
    import sys

    code = (
        "import threading, ipmap.cli, scipy.special, numpy.polynomial as P\n"
        "bar = threading.Barrier(4)\n"
        "errs = []\n"
        "def go(k):\n"
        "    bar.wait()\n"
        "    try:\n"
        "        assert (scipy.special.gamma(5.0) if k % 2 else P.Polynomial([1, 2])(2)) > 4\n"
        "    except Exception as e:\n"
        "        errs.append(repr(e))\n"
        "ts = [threading.Thread(target=go, args=(k,)) for k in range(4)]\n"
        "[t.start() for t in ts]\n"
        "[t.join() for t in ts]\n"
        "print(errs or 'ok')\n"
    )
    for _ in range(3):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert out.stdout.strip() == "ok", out.stdout + out.stderr[-1500:]


def test_a_bad_huge_page_setting_is_one_line(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMPY_MADVISE_HUGEPAGE": "abc"}
    out = subprocess.run(
        [sys.executable, "-m", "cli.main", "--help"], capture_output=True, text=True, env=env
    )
    assert out.returncode == 2
    assert out.stderr.strip() == "error: NUMPY_MADVISE_HUGEPAGE='abc': use 0 or 1"
