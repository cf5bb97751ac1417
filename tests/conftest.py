"""Session fixtures: synthetic scenes and a cost map, built once per test session (per
xdist worker). Shared helpers are in :mod:`tests.support`."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def demo_scene(tmp_path_factory) -> Path:
    """A small synthetic garage in iPlanner CollectedData layout (40 frames)."""
    from ipmap.sim.synth import write_demo_scene

    return write_demo_scene(tmp_path_factory.mktemp("scene") / "garage", seed=3, n_frames=40)


@pytest.fixture(scope="session")
def ramp_scene(tmp_path_factory) -> Path:
    from ipmap.sim.synth import write_demo_scene

    return write_demo_scene(
        tmp_path_factory.mktemp("ramp") / "ramp", seed=4, n_frames=40, ramp=True
    )


@pytest.fixture(scope="session")
def scene_map(demo_scene, tmp_path_factory) -> Path:
    """The demo garage's cost map at 0.1 m cells (quick to build); tests read it, never write
    into it (copy it first)."""
    from ipmap.maps.build import MapConfig
    from ipmap.maps.cost_models import CostConfig
    from ipmap.pipeline import build_map

    out = tmp_path_factory.mktemp("scene_map") / "map"
    build_map(demo_scene, out, map_cfg=MapConfig(cost=CostConfig(resolution_m=0.1)))
    return out
