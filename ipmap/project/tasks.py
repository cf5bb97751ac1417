"""One environment's work: hash its inputs, build its map, export its shards.

:func:`run_environment` is what every backend runs, in this process, in a worker process
or as a Ray task; it never touches the dataset's manifest (the coordinator writes that
once, at the end) and reports failure as a result, not an exception, so one bad
environment never stops the others.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ipmap import __version__
from ipmap.atomic import AtomicFolder, add_owned
from ipmap.config import to_dict
from ipmap.dataset.writer import export_environment
from ipmap.errors import IpmapError, user_message
from ipmap.formats.iplanner_text import write_text_atomic
from ipmap.pipeline import MAP_FILES, build_map
from ipmap.project import stamps
from ipmap.project.spec import EnvSpec
from ipmap.sources import input_files

BUILT, EXPORTED, UNCHANGED, FAILED = "built", "exported", "unchanged", "failed"

#: ``report(env, stage, done, total, finished)``: progress of one stage of one environment.
Report = Callable[[str, str, int, int, bool], None]


@dataclass
class EnvTask:
    spec: EnvSpec
    map_dir: Path
    staging_dir: Path | None
    """Where the environment's dataset folder is written (None: no dataset)."""
    previous_export_key: str | None = None
    """Of this environment's entry in the existing dataset."""
    force: bool = False


@dataclass
class EnvResult:
    name: str
    status: str
    seconds: float = 0.0
    map_key: str | None = None
    export_key: str | None = None
    entry: dict | None = None
    """The manifest entry of a new export (None: keep the previous one, or failed)."""
    summary: dict = field(default_factory=dict)
    error: str | None = None
    traceback: str | None = None

    @property
    def ok(self) -> bool:
        return self.status != FAILED


class ReportBar:
    """A progress bar (``update`` / ``close``) that forwards to a :data:`Report`, at most a
    few times a second so that a queue to another process stays cheap."""

    def __init__(self, report: Report, env: str, stage: str, total: int, every_s: float = 0.2):
        self.report, self.env, self.stage, self.total = report, env, stage, total
        self.done, self.every_s, self._last = 0, every_s, 0.0
        report(env, stage, 0, total, False)

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        if now - self._last >= self.every_s:
            self._last = now
            self.report(self.env, self.stage, self.done, self.total, False)

    def close(self) -> None:
        self.report(self.env, self.stage, self.done, self.total, True)


def _no_report(*_args) -> None:
    return None


def env_keys(spec: EnvSpec, table: dict) -> tuple[str, str]:
    digest = stamps.inputs_digest(table, spec.inputs)
    mk = stamps.map_key(digest, spec.map_config_dict())
    return mk, stamps.export_key(mk, to_dict(spec.export))


def out_of_date(task: EnvTask) -> tuple[str | None, EnvResult | None]:
    """Why this environment must be worked on (by ``stat`` calls alone), or (None, an
    UNCHANGED result) when nothing it depends on changed since its last build and its export
    is in the dataset. A task that runs may still find touched files' contents unchanged."""

    if task.force:
        return "forced", None
    arg = task.spec.source_arg
    missing = [p for p in (arg if isinstance(arg, list) else [arg]) if not Path(p).exists()]
    if missing:
        return f"input {missing[0]} not found (the build will fail)", None
    stamp = stamps.read_stamp(task.map_dir)
    if stamp is None:
        return "never built", None
    if not _map_complete(task.map_dir):
        return "map folder incomplete", None
    try:
        files = input_files(task.spec.source_arg, task.spec.source)
        table = stamps.file_table(files, stamp["inputs"]["files"], hash_changed=False)
    except (OSError, IpmapError, KeyError, TypeError) as exc:
        return f"inputs unreadable ({exc})", None
    if table is None:
        return "input files changed (size, time or set of files)", None
    mk, ek = env_keys(task.spec, table)
    if mk != stamp.get("map_key"):
        settings, recorded = task.spec.map_config_dict(), stamp.get("settings") or {}
        if recorded != settings:
            changed = sorted(k for k in settings if settings[k] != recorded.get(k))
            return f"{' and '.join(changed) or 'map'} settings changed", None
        return "ipmap version changed", None
    if task.staging_dir is not None and ek != task.previous_export_key:
        return (
            "not in the dataset" if task.previous_export_key is None else "export settings changed"
        ), None
    _refresh_stamp(task.map_dir, stamp, table)  # touched, same contents: stat-only next time
    return None, EnvResult(task.spec.name, UNCHANGED, map_key=mk, export_key=ek)


def _map_complete(map_dir: Path) -> bool:
    return all((map_dir / n).is_file() for n in ("map.h5", "cloud.ply", stamps.STAMP))


def _build_map(task: EnvTask, table: dict, mk: str, progress_factory) -> dict:
    """Build into a temporary folder and rename it over the old map only when complete, so
    a failed build leaves the previous map (and its stamp) as they were."""

    spec = task.spec
    own = set(MAP_FILES) | {stamps.STAMP}  # a map folder made before owner records
    with AtomicFolder(task.map_dir, own=own.__contains__, kind="map") as tmp:
        for name in ("cloud.ply", "cloud.ply.json"):  # build_map reuses a cloud still valid
            old = task.map_dir / name
            if old.is_file() and not task.force:
                try:
                    os.link(old, tmp / name)
                except OSError:
                    shutil.copyfile(old, tmp / name)
        # build_map writes only into a map folder ipmap owns: these copies are ipmap's.
        add_owned(tmp, "map", [n for n in ("cloud.ply", "cloud.ply.json") if (tmp / n).exists()])
        summary = build_map(
            spec.source_arg,
            tmp,
            spec.source,
            spec.fusion,
            spec.map,
            progress_factory=progress_factory,
        )
        summary["map"] = str(task.map_dir / "map.h5")
        stamp = {
            "format": stamps.STAMP_FORMAT,
            "ipmap_version": __version__,
            "environment": spec.name,
            "map_key": mk,
            "inputs": {"paths": [str(p) for p in spec.inputs], "files": table},
            "settings": spec.map_config_dict(),
            "summary": summary,
        }
        write_text_atomic(tmp / stamps.STAMP, json.dumps(stamp, indent=1, default=str))
    return summary


def _refresh_stamp(map_dir: Path, stamp: dict, table: dict) -> None:
    """Same contents, new file times: record them so the next check is ``stat``-only."""

    if stamp["inputs"]["files"] != table:
        stamp["inputs"]["files"] = table
        write_text_atomic(map_dir / stamps.STAMP, json.dumps(stamp, indent=1, default=str))


def run_environment(task: EnvTask, report: Report | None = None) -> EnvResult:
    """Bring one environment's map and export up to date; never raises."""

    t0 = time.perf_counter()
    spec = task.spec
    report = report or _no_report

    def bar(total: int, desc: str) -> ReportBar:
        return ReportBar(report, spec.name, desc, total)

    status = UNCHANGED
    summary: dict = {}
    mk = ek = None
    try:
        files = input_files(spec.source_arg, spec.source)
        stamp = stamps.read_stamp(task.map_dir)
        previous = stamp["inputs"]["files"] if stamp else None
        hashing = bar(len(files), "hash inputs")
        table: dict[str, list] = {}
        for f in files:  # one at a time, for the progress bar
            table.update(stamps.file_table([f], previous))
            hashing.update(1)
        hashing.close()
        mk, ek = env_keys(spec, table)
        map_ok = (
            not task.force
            and stamp is not None
            and stamp.get("map_key") == mk
            and _map_complete(task.map_dir)
        )
        if map_ok and stamp is not None:
            _refresh_stamp(task.map_dir, stamp, table)
        else:
            summary["map"] = _build_map(task, table, mk, bar)
            status = BUILT
        entry = None
        if task.staging_dir is not None and (
            status == BUILT or task.force or ek != task.previous_export_key
        ):
            entry, summary["export"] = export_environment(
                spec.source_arg,
                task.map_dir,
                task.staging_dir / spec.name,
                spec.name,
                spec.source,
                spec.export,
                progress_factory=bar,
            )
            entry["build"] = {"map_key": mk, "export_key": ek}
            if status == UNCHANGED:
                status = EXPORTED
        return EnvResult(spec.name, status, time.perf_counter() - t0, mk, ek, entry, summary)
    except Exception as exc:  # reported, never raised: the other environments go on
        error, tb = user_message(exc), None
        if error is None:  # a bug: keep the traceback for the report
            error = f"internal error: {exc.__class__.__name__}: {exc}"
            tb = traceback.format_exc()
    return EnvResult(spec.name, FAILED, time.perf_counter() - t0, mk, ek, None, summary, error, tb)


__all__ = [
    "BUILT",
    "EXPORTED",
    "FAILED",
    "UNCHANGED",
    "EnvResult",
    "EnvTask",
    "ReportBar",
    "out_of_date",
    "run_environment",
]
