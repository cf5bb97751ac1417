"""Help texts: every option explained, defaults shown, no command description cut off."""

from __future__ import annotations

import click
import pytest
from click.testing import CliRunner

from cli.main import cli


def _commands(group: click.Group, prefix: str = "ipmap"):
    for name, cmd in sorted(group.commands.items()):
        yield f"{prefix} {name}", cmd
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, f"{prefix} {name}")


COMMANDS = list(_commands(cli))


def _help(*args: str, width: int = 80) -> str:
    result = CliRunner().invoke(
        cli, [*args, "--help"], terminal_width=width, catch_exceptions=False
    )
    assert result.exit_code == 0, result.output
    return result.output


def test_every_command_is_checked():
    names = {n for n, _ in COMMANDS}
    assert {"ipmap train", "ipmap info", "ipmap config show", "ipmap export-dataset"} <= names


@pytest.mark.parametrize("name,cmd", COMMANDS, ids=[n for n, _ in COMMANDS])
def test_every_option_has_help_and_shows_its_default(name, cmd):
    for p in cmd.params:
        if not isinstance(p, click.Option) or p.hidden:
            continue
        assert p.help and p.help.strip(), f"{name} {p.opts[0]}: no help text"
        default = p.default
        if p.is_flag or default is None or not isinstance(default, int | float | str):
            continue
        assert p.show_default or "[default:" in p.help, (
            f"{name} {p.opts[0]}: default {default!r} not shown"
        )


@pytest.mark.parametrize("group", [cli, cli.commands["config"]], ids=["ipmap", "config"])
def test_command_lists_are_not_cut_off(group):
    args = [] if group is cli else ["config"]
    text = _help(*args, width=80)
    listing = text.split("Commands:")[1]
    assert "..." not in listing, listing
    # the limit click applies at 80 columns
    limit = 80 - 6 - max(len(n) for n in group.commands)
    for name, cmd in group.commands.items():
        short = cmd.get_short_help_str(limit)
        assert short and not short.endswith("..."), (name, short)


def test_info_mentions_datasets_and_leaves_out_frame_selection():
    text = _help("info")
    assert "dataset" in text
    info = cli.commands["info"]
    opts = {o for p in info.params for o in p.opts}
    assert "--intrinsics" in opts and "--depth-topic" in opts
    assert not opts & {"--stride", "--max-frames", "--min-translation", "--min-rotation"}


def test_inspect_lists_only_bag_options():
    opts = {o for p in cli.commands["inspect"].params for o in p.opts}
    assert {"--depth-topic", "--pose-topic", "--extrinsic", "--sync-by"} <= opts
    assert not opts & {
        "--source-type",
        "--iplanner-compat",
        "--no-flat-ground",
        "--stride",
        "--max-frames",
        "--min-translation",
        "--min-rotation",
    }


def test_predict_device_default_matches_train():
    def default(cmd: str, opt: str):
        return next(p.default for p in cli.commands[cmd].params if opt in p.opts)

    assert default("predict", "--device") == default("train", "--device") == "auto"


def test_build_cost_map_help_shows_config_defaults():
    from ipmap.maps.terrain import TerrainConfig

    text = " ".join(_help("build-cost-map", width=200).split())
    assert f"[default: {TerrainConfig().obstacle_height_m}]" in text


def test_skipped_source_options_get_their_defaults():
    from cli.common import source_config, source_options
    from ipmap.config import SourceConfig

    seen = []

    # what inspect takes: no frame-selection or folder-only options at all
    @click.command()
    @source_options(
        skip=(
            "source_type",
            "iplanner_compat",
            "flat_ground",
            "stride",
            "max_frames",
            "min_translation_m",
            "min_rotation_deg",
        )
    )
    def cmd(**kw):
        seen.append(source_config(kw))
        assert kw == {}

    result = CliRunner().invoke(cmd, [], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert seen == [SourceConfig()]
