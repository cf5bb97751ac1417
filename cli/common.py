"""Shared option groups, error handling and progress for the commands."""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

import click

from ipmap.config import FusionConfig, SourceConfig
from ipmap.errors import IpmapError, user_message
from ipmap.registry import SOURCE_KINDS, Registry

from .options import cli_spelling, config_options, make_config


class Extrinsic(click.ParamType):
    """Seven numbers, or else the name of a file."""

    name = "extrinsic"

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, tuple | Path):
            return value
        try:
            vals = tuple(float(v) for v in str(value).replace(",", " ").split())
        except ValueError:
            return value
        if len(vals) != 7:
            self.fail(f"expected x,y,z,qx,qy,qz,qw (7 numbers), got {len(vals)}", param, ctx)
        return vals


class RegistryChoice(click.Choice):
    """The names of a registry of :mod:`ipmap.registry`, read when a value is parsed or the
    help is shown (so entries registered after start-up are offered too, and nothing heavy
    is imported); an alias is accepted and becomes its entry's name."""

    def __init__(self, registry: Registry) -> None:
        self.registry = registry
        self.case_sensitive = True

    @property
    def choices(self) -> tuple[str, ...]:
        return self.registry.names()

    @choices.setter
    def choices(self, value: object) -> None:
        raise AttributeError("the choices are the registry's names")

    def convert(self, value, param, ctx):
        if isinstance(value, str) and value in self.registry:
            return self.registry.canonical(value)
        return super().convert(value, param, ctx)


def source_options(f: Callable | None = None, *, skip: tuple[str, ...] = ()) -> Callable:
    """Options every command that reads a SOURCE takes, one per SourceConfig field; ``skip``:
    the fields that do not apply to a command (``source_config`` leaves them at their
    defaults)."""
    apply = config_options(
        SourceConfig,
        exclude=skip,
        aliases={"time_source": ("--sync-by",)},
        types={"extrinsic": Extrinsic(), "source_type": RegistryChoice(SOURCE_KINDS)},
        metavars={"intrinsics": "FX,FY,CX,CY", "extrinsic": "X,Y,Z,QX,QY,QZ,QW|FILE"},
    )
    return apply if f is None else apply(f)


def source_config(kw: dict) -> SourceConfig:
    """Pop the source options out of a command's keyword arguments."""
    return make_config(SourceConfig, kw)


def fusion_options(f: Callable) -> Callable:
    """One option per FusionConfig field."""
    return config_options(
        FusionConfig,
        aliases={
            "outlier_nb_neighbors": ("--outlier-neighbors",),
            "outlier_std_ratio": ("--outlier-std",),
        },
    )(f)


def fusion_config(kw: dict) -> FusionConfig:
    cfg = make_config(FusionConfig, kw)
    cfg.validate()
    return cfg


def png_output(output: Path) -> Path:
    """An ``-o`` that names a PNG file (not a folder, not another format)."""
    from ipmap.errors import ConfigError

    if output.is_dir():
        raise ConfigError(f"-o {output}: is a folder; give a .png file name")
    if output.suffix.lower() != ".png":
        raise ConfigError(f"-o {output}: the image is written as PNG; name it *.png")
    return output


def handle_errors(f: Callable) -> Callable:
    """Turn IpmapError (and OS errors) into one line on stderr and exit status 2."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        try:
            return f(*args, **kwargs)
        except MemoryError as exc:
            click.echo(f"error: {_input_name(kwargs)}{user_message(exc)}", err=True)
            sys.exit(2)
        except IpmapError as exc:
            # the settings the library names (``overwrite=True``) as this command's options
            click.echo(f"error: {user_message(exc, cli_spelling)}", err=True)
            sys.exit(2)
        except BrokenPipeError:
            # The reader went away (`ipmap ... | head`): nothing to report. Point stdout at
            # /dev/null so that the interpreter's final flush does not fail again.
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            sys.exit(1)
        except OSError as exc:
            click.echo(f"error: {_os_message(exc, kwargs)}", err=True)
            if _hdf5_cannot_close(exc):
                # HDF5 keeps a file it cannot flush open, and freeing it (now or at exit)
                # crashes the process; the output's temporary files are already removed.
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(2)
            sys.exit(2)

    return wrapper


def _os_message(exc: OSError, kwargs: dict) -> str:
    """One line for an OS error: the file, and the reason (HDF5 puts both, and newlines, in
    its message); a full disk names the output being written."""
    import errno
    import re

    text = " ".join(str(exc).split())
    m = re.search(r"filename = '([^']*)'", text)
    name = exc.filename or (m.group(1) if m else None)
    if exc.errno == errno.ENOSPC or "errno = 28" in text:
        out = kwargs.get("output")
        where = f"{out}: " if out else ""
        return f"{where}no space left on device" + (f" (while writing {name})" if name else "")
    reason = exc.strerror or text
    if exc.errno:
        reason = os.strerror(exc.errno) if not exc.strerror else reason
    return f"{name}: {' '.join(str(reason).split())}" if name else " ".join(reason.split())


def _hdf5_cannot_close(exc: OSError) -> bool:
    """An HDF5 write that failed for want of space: h5py then holds a file it cannot close."""
    import errno

    text = str(exc)
    return (exc.errno == errno.ENOSPC or "errno = 28" in text) and "file write failed" in text


#: The argument names of the commands' inputs, in the order they are looked for.
INPUT_ARGS = ("source", "path", "dataset", "project_file", "run", "bag")


def _input_name(kwargs: dict) -> str:
    """``"<input>: "`` for the command's input argument (the file a message is about), or ""."""
    for name in INPUT_ARGS:
        value = kwargs.get(name)
        if isinstance(value, list | tuple):
            value = ", ".join(map(str, value)) if value else None
        if value:
            return f"{value}: "
    return ""


class QuietBar:
    """What :func:`progress` gives where no bar would show (stderr is not a terminal): the part
    of tqdm's interface ipmap uses, without importing tqdm, whose version lookup reads the
    installed packages' metadata (0.03-0.04 s of a 300-frame map build's 1.3 s)."""

    def __init__(self) -> None:
        self.n = 0

    def update(self, n: int = 1) -> None:
        self.n += n

    def refresh(self) -> None:
        pass

    def set_postfix(self, *args, **kwargs) -> None:
        pass

    def close(self) -> None:
        pass


def progress(total: int, desc: str, unit: str = "frame"):
    """A tqdm progress bar on stderr (quiet when stderr is not a terminal)."""
    stream = sys.stderr
    if stream is None or not stream.isatty():  # as tqdm's disable=None decides
        return QuietBar()
    from tqdm import tqdm

    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        file=sys.stderr,
        dynamic_ncols=True,
        disable=None,
        leave=False,
    )


def echo_summary(title: str, summary: dict, as_json: bool = False) -> None:
    if as_json:
        click.echo(json.dumps(summary, indent=1))
        return
    click.echo(title)
    for key, value in summary.items():
        if isinstance(value, dict):
            text = ", ".join(f"{k}: {v}" for k, v in value.items()) or "none"
        elif isinstance(value, list) and value and all(isinstance(v, str) for v in value):
            text = "; ".join(value)
        else:
            text = value
        click.echo(f"  {key.replace('_', ' ')}: {text}")
