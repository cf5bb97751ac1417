"""What `pip install .` ships, and the layers the package shows."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import warnings

import pytest

from tests.support import ROOT

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

SUBPACKAGES = sorted(d.name for d in (ROOT / "ipmap").iterdir() if (d / "__init__.py").is_file())


def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_installs_only_the_ipmap_package():
    st = pyproject()["tool"]["setuptools"]
    want = sorted(["ipmap", "ipmap.cli"] + [f"ipmap.{d}" for d in SUBPACKAGES])
    assert sorted(st["packages"]) == want
    assert all(p == "ipmap" or p.startswith("ipmap.") for p in st["packages"])
    assert st["package-dir"] == {"ipmap.cli": "cli"}
    assert pyproject()["project"]["scripts"] == {"ipmap": "ipmap.cli.main:main"}
    assert (ROOT / "ipmap" / "py.typed").is_file()
    assert "py.typed" in st["package-data"]["ipmap"]


def test_cli_imports_itself_relatively():
    """cli/ runs as `cli` from the repository and as `ipmap.cli` installed: no absolute
    imports of its own modules."""
    for p in sorted((ROOT / "cli").glob("*.py")):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                assert node.module.split(".")[0] != "cli", f"{p.name}: from {node.module} import"
            if isinstance(node, ast.Import):
                assert all(a.name.split(".")[0] != "cli" for a in node.names), p.name


def test_cli_runs_as_ipmap_cli(tmp_path):
    """The package as installed: cli/ mounted at ipmap.cli (what setuptools' package-dir does)."""
    init, folder = str(ROOT / "cli" / "__init__.py"), str(ROOT / "cli")
    code = (
        "import importlib.util, sys, ipmap\n"
        f"spec = importlib.util.spec_from_file_location('ipmap.cli', {init!r}, "
        f"submodule_search_locations=[{folder!r}])\n"
        "m = importlib.util.module_from_spec(spec); sys.modules['ipmap.cli'] = m\n"
        "spec.loader.exec_module(m)\n"
        "from ipmap.cli.main import main\n"
        "assert 'cli' not in sys.modules, 'the top-level cli package was imported'\n"
        "sys.argv = ['ipmap', '--version']\n"
        "main()\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"PYTHONPATH": str(ROOT)},
    )
    assert out.returncode == 0, out.stderr
    assert "ipmap, version" in out.stdout


@pytest.mark.parametrize("sub", SUBPACKAGES)
def test_subpackage_exports_resolve(sub):
    pkg = importlib.import_module(f"ipmap.{sub}")
    assert pkg.__doc__, f"ipmap.{sub} has no docstring"
    names = getattr(pkg, "__all__", None)
    assert names, f"ipmap.{sub} has no __all__"
    for name in names:
        assert getattr(pkg, name) is not None, (sub, name)


def test_moved_modules_still_import_with_a_warning():
    import ipmap

    for old, new in ipmap._MOVED.items():
        sys.modules.pop(old, None)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mod = importlib.import_module(old)
        assert mod is importlib.import_module(new), old
        assert any(new in str(w.message) and w.category is DeprecationWarning for w in caught), old
        sys.modules.pop(old, None)
