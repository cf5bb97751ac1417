"""``ipmap build PROJECT``: every environment's map, then one dataset of all of them.

The coordinator decides what is out of date, hands the rest to a backend, and is the only
writer of the dataset's manifest: workers write their environment's folder under
``<dataset>/.staging/``; once all are done the new folders are swapped into ``envs/`` by
rename and the manifest is written once, atomically, before any old copy is deleted. The
maps folder and the dataset are locked for the whole build. Environments that failed are
not exported again: the dataset keeps their previous copy, if any; the report says why.
"""

from __future__ import annotations

import json
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

from ipmap import __version__
from ipmap.atomic import DirLock, remove_tree
from ipmap.dataset import schema
from ipmap.dataset.writer import (
    STAGING,
    check_dataset_folder,
    commit_environments,
    new_manifest,
    open_dataset,
)
from ipmap.errors import ConfigError, InputError
from ipmap.formats.iplanner_text import write_text_atomic
from ipmap.project.backends import run_tasks
from ipmap.project.spec import Project
from ipmap.project.tasks import FAILED, EnvResult, EnvTask, Report, out_of_date


@dataclass
class BuildReport:
    project: str
    backend: str
    jobs: int
    results: list[EnvResult] = field(default_factory=list)
    dataset: str | None = None
    dataset_environments: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.results)

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in self.results:
            out[r.status] = out.get(r.status, 0) + 1
        return out

    def as_dict(self) -> dict:
        return {
            "format": "ipmap.build-report",
            "ipmap_version": __version__,
            "project": self.project,
            "backend": self.backend,
            "jobs": self.jobs,
            "ok": self.ok,
            "counts": self.counts(),
            "seconds": round(self.seconds, 3),
            "dataset": self.dataset,
            "dataset_environments": self.dataset_environments,
            "environments": [
                {
                    "name": r.name,
                    "status": r.status,
                    "seconds": round(r.seconds, 3),
                    "map_key": r.map_key,
                    "export_key": r.export_key,
                    "error": r.error,
                    "traceback": r.traceback,
                    "summary": r.summary,
                }
                for r in self.results
            ],
        }


def _previous_manifest(dataset_dir: Path | None) -> dict:
    if dataset_dir is None or not (dataset_dir / schema.MANIFEST).is_file():
        return {}
    try:
        return schema.read_manifest(dataset_dir)
    except InputError:
        return {}  # an unreadable manifest: everything is exported again


def _previous_entries(dataset_dir: Path | None, manifest: dict) -> dict[str, dict]:
    """The existing dataset's environments whose files are all still in place."""
    out = {}
    for e in manifest.get("environments", []):
        files = [e.get("env_file", ""), *(s.get("file", "") for s in e.get("shards", []))]
        if all(f and (dataset_dir / f).is_file() for f in files):
            out[e["name"]] = e
    return out


def _commit_dataset(
    dataset_dir: Path, project: Project, entries: list[dict], fresh: set[str], old_names: list[str]
) -> None:
    """Swap the freshly exported folders in, write the manifest, then delete the old copies
    and the environments it no longer lists (only ones the old manifest listed: the names
    ipmap itself wrote)."""

    manifest = {
        **new_manifest(),
        "project": {"path": str(project.path), "sha256": project.sha256},
        "environments": list(entries),
    }
    commit_environments(
        dataset_dir, {n: dataset_dir / STAGING / n for n in fresh}, manifest, drop=old_names
    )


def check_outputs(project: Project) -> None:
    """The maps and the dataset are separate folders (a map folder inside the dataset would
    be deleted as a stale environment, the dataset inside the maps taken for a map)."""
    ds = project.dataset_dir
    if ds is None:
        return
    a, b = project.maps_dir.resolve(), ds.resolve()
    if a == b or a in b.parents or b in a.parents:
        raise ConfigError(
            f"{project.path}: 'maps:' ({project.maps_dir}) and 'dataset:' "
            f"({ds}) overlap; give them separate folders"
        )


def check_dataset_owner(project: Project) -> dict:
    """The existing manifest of the project's dataset ({} when none), once the outputs are
    known to be separate folders and the dataset folder new, empty or ipmap's. A dataset
    assembled with ``export-dataset`` is refused: a project build keeps exactly its own
    environments and would drop the others."""

    check_outputs(project)
    if project.dataset_dir is not None:
        check_dataset_folder(project.dataset_dir)
    manifest = _previous_manifest(project.dataset_dir)
    if manifest.get("environments") and "project" not in manifest:
        raise ConfigError(
            f"{project.dataset_dir}: this dataset was not made by a project "
            f"build, which keeps only its own environments; set another "
            f"'dataset:' in {project.path.name}"
        )
    return manifest


def _selected(project: Project, only: list[str] | None) -> list:
    return [project.env(n) for n in only] if only else list(project.environments)


def _tasks(project: Project, selected: list, previous: dict, force: bool) -> list[EnvTask]:
    ds = project.dataset_dir
    return [
        EnvTask(
            spec,
            project.maps_dir / spec.name,
            ds / STAGING if ds is not None else None,
            (previous.get(spec.name) or {}).get("build", {}).get("export_key"),
            force,
        )
        for spec in selected
    ]


def plan_project(
    project: Project, only: list[str] | None = None, force: bool = False
) -> dict[str, str | None]:
    """What a build would do, without doing it: environment -> why it is out of date (None:
    up to date)."""
    selected = _selected(project, only)
    previous = _previous_entries(project.dataset_dir, _previous_manifest(project.dataset_dir))
    return {t.spec.name: out_of_date(t)[0] for t in _tasks(project, selected, previous, force)}


def build_project(
    project: Project,
    jobs: int = 1,
    only: list[str] | None = None,
    backend: str = "local",
    address: str | None = None,
    force: bool = False,
    on_progress: Report | None = None,
    on_result=None,
    on_start=None,
) -> BuildReport:
    """Bring every (or every ``only``) environment's map and export up to date and write
    the dataset and ``build-report.json``. Returns the report; check ``report.ok``."""

    t0 = time.perf_counter()
    check_dataset_owner(project)  # refused before anything is created
    ds = project.dataset_dir
    with ExitStack() as held:
        # One build of these folders at a time: workers write map folders and staging.
        held.enter_context(DirLock(project.maps_dir, "maps folder"))
        if ds is not None:
            held.enter_context(open_dataset(ds))  # locked; what a killed run left undone
        if on_start is not None:
            on_start()
        report = _build_locked(project, jobs, only, backend, address, force, on_progress, on_result)
    report.seconds = time.perf_counter() - t0
    project.report_path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(project.report_path, json.dumps(report.as_dict(), indent=1, default=str))
    return report


def _build_locked(
    project: Project,
    jobs: int,
    only: list[str] | None,
    backend: str,
    address: str | None,
    force: bool,
    on_progress: Report | None,
    on_result,
) -> BuildReport:
    selected = _selected(project, only)
    chosen = {e.name for e in selected}
    ds = project.dataset_dir
    old_manifest = check_dataset_owner(project)
    previous = _previous_entries(ds, old_manifest)
    report = BuildReport(str(project.path), backend, jobs)
    results: dict[str, EnvResult] = {}

    def done(result: EnvResult) -> None:
        results[result.name] = result
        if on_result is not None:
            on_result(result)

    tasks = []
    for task in _tasks(project, selected, previous, force):
        _why, unchanged = out_of_date(task)
        if unchanged is not None:
            done(unchanged)
        else:
            tasks.append(task)
    run_tasks(tasks, backend, jobs, on_progress or (lambda *a: None), done, address)
    report.results = [results[e.name] for e in selected]

    if ds is not None:
        entries, fresh = [], set()
        for spec in project.environments:
            r = results.get(spec.name)
            if r is not None and r.status == FAILED:
                # Its previous export stays, as its previous map folder does: a failed
                # rebuild never costs the dataset an environment it had.
                if spec.name in previous:
                    entries.append(previous[spec.name])
                continue
            if r is not None and r.entry is not None:
                entries.append(r.entry)
                fresh.add(spec.name)
            elif spec.name in previous and (r is not None or spec.name not in chosen):
                entries.append(previous[spec.name])
        same = (
            not fresh
            and entries == old_manifest.get("environments")
            and old_manifest.get("project", {}).get("sha256") == project.sha256
        )
        if entries:
            if not same:
                old_names = [
                    e["name"]
                    for e in old_manifest.get("environments", [])
                    if isinstance(e, dict) and isinstance(e.get("name"), str)
                ]
                _commit_dataset(ds, project, entries, fresh, old_names)
            report.dataset = str(ds)
        remove_tree(ds / STAGING)  # nothing to export: an existing dataset stays as it was
        report.dataset_environments = [e["name"] for e in entries]
    return report


__all__ = [
    "STAGING",
    "BuildReport",
    "build_project",
    "check_dataset_owner",
    "check_outputs",
    "plan_project",
]
