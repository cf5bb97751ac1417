from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def shared(*parts: str) -> Path:
    """A path under ../shared/data; the test skips (with the reason) when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared test data not found: {p}")
    return p


@pytest.fixture(scope="session")
def demo_scene(tmp_path_factory) -> Path:
    """A small synthetic garage in iPlanner CollectedData layout (40 frames)."""
    from ipmap.synth import write_demo_scene

    return write_demo_scene(tmp_path_factory.mktemp("scene") / "garage", seed=3, n_frames=40)


@pytest.fixture(scope="session")
def ramp_scene(tmp_path_factory) -> Path:
    from ipmap.synth import write_demo_scene

    return write_demo_scene(tmp_path_factory.mktemp("ramp") / "ramp", seed=4, n_frames=40,
                            ramp=True)


@pytest.fixture(scope="session")
def scene_map(demo_scene, tmp_path_factory) -> Path:
    """The demo garage's cost map at 0.1 m cells (quick to build); tests read it, never write
    into it (copy it first)."""
    from ipmap.cost_models import CostConfig
    from ipmap.mapping import MapConfig
    from ipmap.pipeline import build_map

    out = tmp_path_factory.mktemp("scene_map") / "map"
    build_map(demo_scene, out, map_cfg=MapConfig(cost=CostConfig(resolution_m=0.1)))
    return out


def run_cli(*args: str):
    from cli.main import cli

    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def assert_clean_error(result, *fragments: str) -> str:
    """Non-zero exit, exactly one line of output that starts with 'error:', no traceback."""
    text = (result.output or "").strip()
    assert result.exit_code != 0, text
    assert "Traceback" not in text, text
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1, text
    assert lines[0].startswith("error:"), text
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    return lines[0]
