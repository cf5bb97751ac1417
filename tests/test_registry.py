"""ipmap.registry: the generic registry, and the built-in entries behind its Protocols."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass

import pytest

from ipmap.errors import ConfigError
from ipmap.registry import COST_MODELS, EXPORT_FORMATS, SOURCE_KINDS, Registry, join_choices
from tests.support import ROOT


@dataclass
class Thing:
    name: str


def test_names_keep_registration_order_and_aliases_resolve():
    reg: Registry[Thing] = Registry("thing")
    b, a = reg.register(Thing("b")), reg.register(Thing("a"), aliases=("old-a",))
    assert reg.names() == ("b", "a")
    assert reg.get("a") is a and reg.get("old-a") is a and reg.get("b") is b
    assert reg.canonical("old-a") == "a" and "old-a" in reg and "c" not in reg
    assert reg.entries() == [b, a]
    assert reg.find("c") is None and reg.find("old-a") is a


def test_unknown_name_is_one_line_listing_the_choices():
    reg: Registry[Thing] = Registry("thing")
    reg.register(Thing("x"))
    reg.register(Thing("y"))
    with pytest.raises(ConfigError) as exc:
        reg.get("z")
    assert str(exc.value) == "unknown thing 'z' (choose from x, y)"


def test_taken_names_are_refused_unless_replaced():
    reg: Registry[Thing] = Registry("thing")
    first = reg.register(Thing("x"), aliases=("ex",))
    with pytest.raises(ValueError, match="already registered"):
        reg.register(Thing("x"))
    with pytest.raises(ValueError, match="already registered"):
        reg.register(Thing("ex"))
    with pytest.raises(ValueError, match="already registered"):
        reg.register(Thing("y"), aliases=("ex",))
    second = reg.register(Thing("x"), replace=True)
    assert reg.get("x") is second is not first
    reg.unregister("x")
    assert reg.names() == () and "ex" not in reg


def test_builtins_are_named_without_importing_their_modules():
    """The CLI lists the choices and config files are checked without numpy: the names come
    from the plug-in mapping, and a module is imported when its entry is asked for."""
    code = (
        "import sys, json; from ipmap.registry import SOURCE_KINDS, COST_MODELS, "
        "EXPORT_FORMATS as E; import ipmap.config as c; "
        "c.SourceConfig(source_type='tum').validate(); "
        "names = [SOURCE_KINDS.names(), COST_MODELS.names(), E.names()]; "
        "before = 'numpy' in sys.modules; E.get('iplanner'); "
        "print(json.dumps([names, before, 'ipmap.dataset.iplanner_export' in sys.modules]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        check=True,
        text=True,
        capture_output=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    ).stdout
    names, numpy_before, loaded = json.loads(out)
    assert names == [
        ["iplanner", "tum", "7scenes", "rosbag"],
        ["esdf", "iplanner"],
        ["hdf5", "iplanner"],
    ]
    assert numpy_before is False and loaded is True


def test_builtin_entries_follow_their_protocols():
    import ipmap.dataset.iplanner_export
    import ipmap.dataset.writer
    import ipmap.maps.cost_models
    import ipmap.sources.iplanner
    import ipmap.sources.rosbag

    kinds = {k.name: k for k in SOURCE_KINDS.entries()}
    assert list(kinds) == ["iplanner", "tum", "7scenes", "rosbag"]
    assert kinds["iplanner"] is ipmap.sources.iplanner.SOURCE
    assert all(
        k.description and callable(k.looks_like) and callable(k.open) for k in kinds.values()
    )
    assert kinds["rosbag"] is ipmap.sources.rosbag.SOURCE
    assert {"depth_topic", "time_source"} <= kinds["rosbag"].own_fields
    models = {m.name: m for m in COST_MODELS.entries()}
    assert isinstance(models["esdf"], ipmap.maps.cost_models.ESDFCostModel)
    assert isinstance(models["iplanner"], ipmap.maps.cost_models.IPlannerRecipeModel)
    # the numbers the if/elif chains held before
    assert (models["esdf"].collision_cost, models["iplanner"].collision_cost) == (1.0, 0.5)
    assert models["esdf"].fusion_voxel_m(0.05) == 0.05
    assert models["iplanner"].fusion_voxel_m(0.1) == pytest.approx(0.09)
    formats = {f.name: f for f in EXPORT_FORMATS.entries()}
    assert isinstance(formats["hdf5"], ipmap.dataset.writer.HDF5Shards)
    assert isinstance(formats["iplanner"], ipmap.dataset.iplanner_export.IPlannerTrainingFolders)


def test_default_fusion_voxel_and_collision_threshold_come_from_the_model(scene_map):
    from ipmap.config import CostConfig
    from ipmap.dataset.goals import collision_cost
    from ipmap.maps.build import MapConfig
    from ipmap.maps.costmap import CostMap
    from ipmap.pipeline import default_fusion_config

    for model, voxel in (("esdf", 0.1), ("iplanner", 0.09)):
        cfg = MapConfig(cost=CostConfig(model=model, resolution_m=0.1))
        assert default_fusion_config(cfg).voxel_size_m == voxel
    cm = CostMap.load(scene_map)
    assert collision_cost(cm) == 1.0
    cm.metadata["map_config"]["cost"]["model"] = "iplanner"
    assert collision_cost(cm) == 0.5
    cm.metadata["map_config"]["cost"]["model"] = "some-plug-in-not-loaded"
    assert collision_cost(cm) == 1.0


def test_cli_choices_are_the_registries_names():
    from cli.build_cost_map import build_cost_map_cmd
    from cli.dataset import export_dataset_cmd
    from cli.fuse import fuse_cmd

    def choices(cmd, name):
        return tuple(next(p for p in cmd.params if p.name == name).type.choices)

    assert choices(fuse_cmd, "source_type") == SOURCE_KINDS.names()
    assert choices(build_cost_map_cmd, "model") == COST_MODELS.names()
    assert choices(export_dataset_cmd, "format") == EXPORT_FORMATS.names()


def test_cli_takes_an_alias_as_its_entry_name():
    import click

    from cli.common import RegistryChoice

    reg: Registry[Thing] = Registry("thing")
    reg.register(Thing("new"), aliases=("old",))

    @click.command()
    @click.option("--thing", type=RegistryChoice(reg))
    def cmd(thing):
        click.echo(thing)

    from click.testing import CliRunner

    assert CliRunner().invoke(cmd, ["--thing", "old"]).output == "new\n"
    assert CliRunner().invoke(cmd, ["--thing", "new"]).output == "new\n"
    r = CliRunner().invoke(cmd, ["--thing", "other"])
    assert r.exit_code == 2 and "'other' is not 'new'" in r.output
    assert "[new]" in CliRunner().invoke(cmd, ["--help"]).output


def test_config_checks_follow_the_registries():
    from ipmap.config import CostConfig, ExportConfig, SourceConfig, check_ranges

    with pytest.raises(
        ConfigError,
        match="source_type must be one of iplanner, tum, 7scenes, rosbag or null, got 'x'",
    ):
        SourceConfig(source_type="x").validate()
    with pytest.raises(ConfigError, match="model must be one of esdf, iplanner, got 'x'"):
        check_ranges(CostConfig(model="x"))
    with pytest.raises(ConfigError, match="format must be one of hdf5, iplanner, got 'x'"):
        ExportConfig(format="x").validate()
    COST_MODELS.register(Thing("extra"))  # type: ignore[arg-type]
    try:
        check_ranges(CostConfig(model="extra"))
        with pytest.raises(ConfigError, match="one of esdf, iplanner, extra, got 'x'"):
            check_ranges(CostConfig(model="x"))
    finally:
        COST_MODELS.unregister("extra")


def test_join_choices():
    assert join_choices(["a"]) == "a"
    assert join_choices(["a", "b", "c"]) == "a, b or c"
    assert join_choices(["a", "b"], "and") == "a and b"


def test_a_builtin_name_is_taken_before_its_module_is_imported():
    reg: Registry[Thing] = Registry("thing", {"tum": "ipmap.sources.tum"})
    with pytest.raises(ValueError, match="already registered"):
        reg.register(Thing("tum"))
    mine = reg.register(Thing("tum"), replace=True)
    assert reg.get("tum") is mine and reg.names() == ("tum",)
