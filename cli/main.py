"""The ``ipmap`` command group."""

from __future__ import annotations

import click

from ipmap import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="ipmap")
def cli() -> None:
    """ipmap: robot recordings -> cost maps and training data for iPlanner-style planners."""


def _register() -> None:
    from .bags import inspect_cmd
    from .build import build_cmd
    from .build_cost_map import build_cost_map_cmd
    from .config import config_cmd
    from .dataset import export_dataset_cmd, validate_cmd
    from .demo import demo_cmd
    from .evaluate import evaluate_cmd
    from .extract import extract_cmd
    from .fuse import fuse_cmd
    from .info import info_cmd
    from .render import render_cmd
    from .train import predict_cmd, train_cmd

    for cmd in (
        build_cmd,
        build_cost_map_cmd,
        config_cmd,
        demo_cmd,
        evaluate_cmd,
        export_dataset_cmd,
        extract_cmd,
        fuse_cmd,
        info_cmd,
        inspect_cmd,
        predict_cmd,
        render_cmd,
        train_cmd,
        validate_cmd,
    ):
        cli.add_command(cmd)


_register()


def main() -> None:
    import signal

    from . import _abort_start_up
    from .fast_exit import run

    if signal.getsignal(signal.SIGINT) is _abort_start_up:  # see cli._guard_start_up
        signal.signal(signal.SIGINT, signal.default_int_handler)
    run(lambda: cli(prog_name="ipmap"))


if __name__ == "__main__":
    main()
