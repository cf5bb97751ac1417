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


def parse_floats(text: str | None, n: tuple[int, ...], name: str) -> tuple[float, ...] | None:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.replace(",", " ").split())
    except ValueError:
        raise click.BadParameter(f"{text!r}: expected numbers separated by commas",
                                 param_hint=name) from None
    if len(vals) not in n:
        raise click.BadParameter(f"expected {' or '.join(map(str, n))} numbers, got {len(vals)}",
                                 param_hint=name)
    return vals


def parse_extrinsic_option(text: str | None) -> tuple[float, ...] | str | None:
    """Seven numbers, or else the name of a file."""
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.replace(",", " ").split())
    except ValueError:
        return text
    if len(vals) != 7:
        raise click.BadParameter(f"expected x,y,z,qx,qy,qz,qw (7 numbers), got {len(vals)}",
                                 param_hint="--extrinsic")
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
    """Options every command that reads a SOURCE takes; they fill a SourceConfig. ``skip``:
    the parameter names of options that do not apply to a command (``source_config`` fills
    in their defaults)."""
    opts = [
        click.option("--source-type", type=RegistryChoice(SOURCE_KINDS),
                     help="Force the source kind instead of auto-detecting it."),
        click.option("--intrinsics", metavar="FX,FY,CX,CY",
                     help="Intrinsics for sources without them (TUM); overrides a bag's "
                          "CameraInfo."),
        click.option("--iplanner-compat", is_flag=True,
                     help="iPlanner's own pose approximation (unrotated extrinsic, flat ground)."),
        click.option("--no-flat-ground", is_flag=True,
                     help="With --iplanner-compat: keep base pitch and z."),
        click.option("--sync-tolerance", type=float, default=0.02, show_default=True,
                     help="Largest image-to-pose time gap, seconds."),
        click.option("--stride", type=int, default=1, show_default=True,
                     help="Use every N-th frame."),
        click.option("--depth-topic", help="Bags: depth image topic (auto when unambiguous)."),
        click.option("--camera-info-topic", help="Bags: CameraInfo topic for the intrinsics."),
        click.option("--pose-topic",
                     help="Bags: Odometry / PoseStamped / PoseWithCovarianceStamped topic, or "
                          "'tf' for the TF tree."),
        click.option("--world-frame", help="Bags: frame the poses are expressed in."),
        click.option("--camera-frame", help="Bags: depth optical frame (default: frame_id)."),
        click.option("--base-frame",
                     help="Bags: robot base frame (child of a PoseStamped topic, parent of "
                          "--extrinsic)."),
        click.option("--extrinsic", metavar="X,Y,Z,QX,QY,QZ,QW|FILE",
                     help="Bags: camera optical frame in the base frame (numbers, or a "
                          "camera_extrinsic.txt / 4x4 file); replaces the recorded one."),
        click.option("--sync-by", type=click.Choice(["header", "log"]), default="header",
                     show_default=True,
                     help="Bags: match images to poses by header stamps or log times."),
        click.option("--max-frames", type=int, help="Use at most N frames."),
        click.option("--min-translation", type=float, default=0.0, show_default=True,
                     help="Keyframes: minimum camera motion, metres."),
        click.option("--min-rotation", type=float, default=0.0, show_default=True,
                     help="Keyframes: minimum camera rotation, degrees."),
    ]

    def apply(g: Callable) -> Callable:
        for opt in reversed(opts):
            g = opt(g)
        if skip:
            g.__click_params__ = [p for p in g.__click_params__ if p.name not in skip]
        return g

    return apply if f is None else apply(f)


def _source_option_defaults() -> dict:
    """What a command given none of the source options receives for them."""
    cmd = click.Command("defaults", params=source_options(lambda: None).__click_params__)
    return dict(cmd.make_context("defaults", []).params)


def source_config(kw: dict) -> SourceConfig:
    """Pop the source options out of a command's keyword arguments."""
    for name, default in _source_option_defaults().items():
        kw.setdefault(name, default)
    return SourceConfig(
        source_type=kw.pop("source_type"),
        intrinsics=parse_floats(kw.pop("intrinsics"), (4,), "--intrinsics"),
        iplanner_compat=kw.pop("iplanner_compat"),
        flat_ground=False if kw.pop("no_flat_ground") else None,
        sync_tolerance_s=kw.pop("sync_tolerance"),
        stride=kw.pop("stride"),
        depth_topic=kw.pop("depth_topic"),
        camera_info_topic=kw.pop("camera_info_topic"),
        pose_topic=kw.pop("pose_topic"),
        world_frame=kw.pop("world_frame"),
        camera_frame=kw.pop("camera_frame"),
        base_frame=kw.pop("base_frame"),
        extrinsic=parse_extrinsic_option(kw.pop("extrinsic")),
        time_source=kw.pop("sync_by"),
        max_frames=kw.pop("max_frames"),
        min_translation_m=kw.pop("min_translation"),
        min_rotation_deg=kw.pop("min_rotation"),
    )


def fusion_options(f: Callable) -> Callable:
    opts = [
        click.option("--voxel-size", type=float, default=0.05, show_default=True,
                     help="Voxel edge, metres (one output point per voxel)."),
        click.option("--min-depth", type=float, default=0.2, show_default=True,
                     help="Discard depth below this, metres."),
        click.option("--max-depth", type=float, default=10.0, show_default=True,
                     help="Discard depth beyond this, metres."),
        click.option("--min-points-per-voxel", type=int, default=1, show_default=True,
                     help="Drop voxels hit by fewer raw points."),
        click.option("--outlier-neighbors", type=int, default=0, show_default=True,
                     help="Statistical outlier removal: neighbours (0 = off)."),
        click.option("--outlier-std", type=float, default=2.0, show_default=True,
                     help="Statistical outlier removal: std ratio."),
        click.option("--tsdf", is_flag=True, help="Fuse with a TSDF (Open3D VoxelBlockGrid)."),
    ]
    for opt in reversed(opts):
        f = opt(f)
    return f


def fusion_config(kw: dict) -> FusionConfig:
    cfg = FusionConfig(
        voxel_size_m=kw.pop("voxel_size"), min_depth_m=kw.pop("min_depth"),
        max_depth_m=kw.pop("max_depth"), min_points_per_voxel=kw.pop("min_points_per_voxel"),
        outlier_nb_neighbors=kw.pop("outlier_neighbors"), outlier_std_ratio=kw.pop("outlier_std"),
        tsdf=kw.pop("tsdf"),
    )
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
            click.echo(f"error: {user_message(exc)}", err=True)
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
        return (f"{where}no space left on device"
                + (f" (while writing {name})" if name else ""))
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


def progress(total: int, desc: str, unit: str = "frame"):
    """A tqdm progress bar on stderr (quiet when stderr is not a terminal)."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                disable=None, leave=False)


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
