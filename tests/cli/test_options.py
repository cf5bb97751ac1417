"""Each setting declared once: the config classes give the options (name, default, help,
choices, range), every field is reachable, and errors name settings the way the reader gives
them (``overwrite=True`` through the API, ``--overwrite`` on the command line)."""

from __future__ import annotations

import dataclasses

import click
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from cli.common import RegistryChoice, handle_errors
from cli.main import cli
from cli.options import ConfigOption, config_options, field_docs, flag_name, plain
from ipmap.config import (
    CostConfig,
    ExportConfig,
    FusionConfig,
    MapConfig,
    SourceConfig,
    TerrainConfig,
    TrainConfig,
    choices,
)
from ipmap.errors import ConfigError, InputError, setting
from tests.support import assert_clean_error, run_cli

CONFIGS = (
    SourceConfig,
    FusionConfig,
    TerrainConfig,
    CostConfig,
    MapConfig,
    ExportConfig,
    TrainConfig,
)
#: The options named otherwise than flag_name() says: fields whose name says little outside
#: their class. Nothing else may differ from the rule.
RENAMED = {(TerrainConfig, "mode"): "--terrain", (CostConfig, "model"): "--cost-model"}
#: The classes whose fields build-cost-map's --config file sets (by section).
MAP_FILE_SECTIONS = {
    TerrainConfig: "terrain",
    CostConfig: "cost",
    FusionConfig: "fusion",
    MapConfig: "map",
}


def _config_options():
    for name, cmd in sorted(cli.commands.items()):
        for p in cmd.params:
            if isinstance(p, ConfigOption):
                yield name, cmd, p


def _shown(p: click.Option) -> str:
    return next(o for o in p.opts if o not in p.aliases)


def test_every_config_field_has_an_option_or_a_config_file_entry():
    from cli.config import map_yaml
    from ipmap.pipeline import map_configs, map_sections

    with_option = {(p.config_cls, p.field) for _, _, p in _config_options()}
    shown = map_yaml()
    for cls in CONFIGS:
        for f in dataclasses.fields(cls):
            default = getattr(cls(), f.name)
            if (cls, f.name) in with_option or dataclasses.is_dataclass(default):
                continue
            # File-only: build-cost-map --config reads it and `ipmap config show map` lists it
            # with its meaning.
            assert cls in MAP_FILE_SECTIONS, f"{cls.__name__}.{f.name}: no option, no file"
            assert f"{f.name}:" in shown, f"{cls.__name__}.{f.name}: not in config show map"
            section = MAP_FILE_SECTIONS[cls]
            data = {f.name: default} if section == "map" else {section: {f.name: default}}
            sections, rest = map_sections(data, "test")
            assert not rest
            map_configs(sections, "test")


def test_train_export_fuse_and_source_options_cover_every_field():
    for command, cls in (
        ("train", TrainConfig),
        ("export-dataset", ExportConfig),
        ("fuse", FusionConfig),
        ("fuse", SourceConfig),
    ):
        have = {
            p.field
            for p in cli.commands[command].params
            if isinstance(p, ConfigOption) and p.config_cls is cls
        }
        assert have == {f.name for f in dataclasses.fields(cls)}, (command, cls.__name__)


def test_options_follow_one_spelling_rule():
    seen: dict[tuple, str] = {}
    for name, _, p in _config_options():
        key = (p.config_cls, p.field)
        want = RENAMED.get(key, flag_name(p.field))
        assert _shown(p) == want, (name, p.field, p.opts)
        assert p.name == p.field  # the parameter is the field
        assert seen.setdefault(key, want) == want
    for name, cmd in cli.commands.items():  # one parameter per field: given_values pops by name
        params = [p.name for p in cmd.params]
        assert len(params) == len(set(params)), name
    assert flag_name("voxel_size_m") == "--voxel-size"
    assert flag_name("goal_max_bearing_deg") == "--goal-max-bearing"
    assert flag_name("max_slope_rad") == "--max-slope" and flag_name("esdf_3d") == "--esdf-3d"
    assert flag_name("sync_tolerance_s") == "--sync-tolerance"
    assert flag_name("max_seconds") == "--max-seconds"


def test_map_file_shorthands_are_the_option_names():
    from ipmap.pipeline import MAP_SHORTHANDS

    classes = {v: k for k, v in MAP_FILE_SECTIONS.items()}
    for short, (section, field) in MAP_SHORTHANDS.items():
        flag = RENAMED.get((classes[section], field), flag_name(field))
        assert short == flag[2:].replace("-", "_"), (short, section, field)


def test_defaults_help_and_choices_come_from_the_config_classes():
    for name, cmd, p in _config_options():
        cls, field = p.config_cls, p.field
        doc = plain(field_docs(cls)[field])
        assert p.help.startswith(doc), (name, field)
        if p.default is not None:
            value = p.type_cast_value(click.Context(cmd), p.default)
            assert value == getattr(cls(), field), (name, field)
        else:
            assert getattr(cls(), field) is None or "[default:" in p.help, (name, field)
        if isinstance(p.type, RegistryChoice):  # a plug-in point: the registry's names
            assert choices(cls, field) is None, (name, field)
        elif isinstance(p.type, click.Choice):
            assert tuple(p.type.choices) == choices(cls, field), (name, field)
        elif choices(cls, field) is not None:
            pytest.fail(f"{name} {_shown(p)}: a choice field without click.Choice")


def test_old_spellings_are_hidden_aliases():
    fuse = cli.commands["fuse"]
    ctx = fuse.make_context(
        "fuse",
        [
            "src",
            "-o",
            "x.ply",
            "--outlier-neighbors",
            "7",
            "--outlier-std",
            "1.5",
            "--sync-by",
            "log",
        ],
    )
    assert ctx.params["outlier_nb_neighbors"] == 7 and ctx.params["outlier_std_ratio"] == 1.5
    assert ctx.params["time_source"] == "log"
    text = CliRunner().invoke(cli, ["fuse", "--help"], terminal_width=200).output
    assert "--outlier-nb-neighbors" in text and "--time-source" in text
    for old in ("--outlier-neighbors", "--outlier-std ", "--sync-by"):
        assert old not in text, old


def test_a_value_out_of_range_names_the_option(tmp_path):
    r = run_cli("fuse", tmp_path / "nothing", "-o", tmp_path / "c.ply", "--voxel-size", "-1")
    assert_clean_error(r, "--voxel-size must be a positive number, got -1.0")
    r = run_cli("train", tmp_path / "nothing", "-o", tmp_path / "run", "--image-size", "8x8")
    if "needs torch" not in r.output:
        assert_clean_error(r, "--image-size must be 2 values, each an integer >= 32")


def test_tuple_options_read_their_text_form():
    ctx = cli.commands["export-dataset"].make_context(
        "export-dataset",
        [
            "src",
            "--map",
            "m",
            "-o",
            "d",
            "--image-size",
            "90x160",
            "--goal-distance",
            "2,6",
            "--lookahead-frames",
            "1,5,9",
        ],
    )
    assert ctx.params["image_size"] == (90, 160)
    assert ctx.params["goal_distance_m"] == (2.0, 6.0)
    assert ctx.params["lookahead_frames"] == (1, 5, 9)


# -- errors name settings ------------------------------------------------------------------
def test_a_setting_reads_as_the_api_and_as_the_command_line_spell_it():
    msg = (
        f"{setting('tsdf', False)}; {setting('voxel_size_m', 0.1)}; "
        f"{setting('overwrite', True)}; {setting('time_source', 'log')}; "
        f"{setting('intrinsics', ['fx', 'fy', 'cx', 'cy'])}; {setting('robot_radius_m')}"
    )

    @click.command()
    @config_options(FusionConfig, ["tsdf", "voxel_size_m"])
    @config_options(SourceConfig, ["time_source", "intrinsics"])
    @click.option("--overwrite", is_flag=True)
    @handle_errors
    def cmd(**kw):
        raise ConfigError(msg)

    assert str(ConfigError(msg)) == (
        "tsdf=False; voxel_size_m=0.1; overwrite=True; "
        "time_source='log'; intrinsics=(fx, fy, cx, cy); "
        "robot_radius_m"
    )
    r = CliRunner().invoke(cmd, [])
    # robot_radius_m: this command has no option for it (a config file sets it)
    assert r.output.strip() == (
        "error: --no-tsdf; --voxel-size 0.1; --overwrite; "
        "--time-source log; --intrinsics fx,fy,cx,cy; robot_radius_m"
    )


def test_replace_refusal_names_overwrite_in_the_api_and_the_cli(demo_scene, tmp_path):
    from ipmap.atomic import check_replaceable
    from ipmap.pipeline import build_map

    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "mine.txt").write_text("a user's file")
    with pytest.raises(InputError) as err:
        check_replaceable(taken, overwrite=False)
    assert "(use overwrite=True to replace it)" in str(err.value)
    assert "--" not in str(err.value)
    with pytest.raises(InputError, match=r"use overwrite=True"):
        build_map(demo_scene, tmp_path / "m", iplanner_out=taken)
    r = run_cli("build-cost-map", demo_scene, "-o", tmp_path / "m", "--iplanner-out", taken)
    assert_clean_error(r, f"{taken}: already exists (use --overwrite to replace it)")
    assert (taken / "mine.txt").read_text() == "a user's file"


def test_bag_only_settings_are_named_as_fields_through_the_api(demo_scene):
    from ipmap.sources import open_source

    with pytest.raises(ConfigError) as err:
        open_source(demo_scene, SourceConfig(time_source="log", depth_topic="/d"))
    assert "depth_topic, time_source='log' only apply to ROS bags" in str(err.value)
    r = run_cli("info", demo_scene, "--time-source", "log", "--depth-topic", "/d")
    assert_clean_error(r, "--depth-topic, --time-source log only apply to ROS bags")


# -- validate() on every config, before any work ---------------------------------------------
@pytest.mark.parametrize("cls", CONFIGS, ids=[c.__name__ for c in CONFIGS])
def test_every_config_refuses_a_bad_choice_naming_the_field(cls):
    cls().validate()
    fields = [f.name for f in dataclasses.fields(cls) if choices(cls, f.name)]
    for name in fields:
        with pytest.raises(ConfigError, match=f"{name} must be one of"):
            dataclasses.replace(cls(), **{name: "bogus"}).validate()
    if cls is MapConfig:  # through its nested configs
        with pytest.raises(ConfigError, match="map config: cost: model must be one of"):
            MapConfig(cost=CostConfig(model="bogus")).validate()


def test_bad_cost_model_is_refused_before_fusion_and_terrain(demo_scene, tmp_path, monkeypatch):
    import ipmap.fusion.cloud
    import ipmap.maps.build
    from ipmap.maps.build import build_cost_map
    from ipmap.pipeline import build_map

    def must_not_run(*args, **kwargs):
        raise AssertionError("work started before the config was checked")

    monkeypatch.setattr(ipmap.fusion.cloud, "fuse", must_not_run)
    monkeypatch.setattr(ipmap.maps.build, "classify", must_not_run)
    bad = MapConfig(cost=CostConfig(model="bogus"))
    with pytest.raises(ConfigError, match="cost: model must be one of esdf, iplanner"):
        build_map(demo_scene, tmp_path / "m", map_cfg=bad)
    assert not (tmp_path / "m").exists()
    with pytest.raises(ConfigError, match="cost: model must be one of esdf, iplanner"):
        build_cost_map(np.zeros((10, 3)), bad)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"cost_model": "bogus"}))
    r = run_cli("build-cost-map", demo_scene, "-o", tmp_path / "m", "--config", cfg)
    assert_clean_error(r, "c.yaml", "model must be one of esdf, iplanner")


def test_cross_field_rules_are_checked_by_validate():
    with pytest.raises(ConfigError, match="fusion: need min_depth_m < max_depth_m"):
        FusionConfig(min_depth_m=5.0, max_depth_m=1.0).validate()
    with pytest.raises(ConfigError, match="export: goal_distance_m must be"):
        ExportConfig(goal_distance_m=(5.0, 1.0)).validate()
    with pytest.raises(ConfigError, match="train: the bev grid needs at least 8 cells"):
        TrainConfig(input="bev", bev_cell_m=2.0).validate()
    with pytest.raises(ConfigError, match="train: epochs must be an integer >= 1"):
        TrainConfig(epochs=0).validate()


def test_cross_field_errors_name_the_options_on_the_command_line(tmp_path):
    r = run_cli(
        "fuse",
        tmp_path / "nothing",
        "-o",
        tmp_path / "c.ply",
        "--min-depth",
        "5",
        "--max-depth",
        "1",
    )
    assert_clean_error(r, "fusion: need --min-depth < --max-depth, got 5.0, 1.0")
