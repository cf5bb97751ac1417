"""``ipmap build PROJECT``: every environment of a project file, in parallel, into one
dataset."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from .common import handle_errors

if TYPE_CHECKING:
    from ipmap.project import EnvResult

#: ipmap.project.backends.BACKENDS, spelled out: that module is slow to import and ``--help``
#: must not be (tests/test_speed_paths.py checks that the two agree).
BACKENDS = ("local", "inline", "ray")


def default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class ProjectProgress:
    """One progress bar per running environment, showing its current stage."""

    def __init__(self) -> None:
        from tqdm import tqdm

        self._tqdm = tqdm
        self.bars: dict[str, tuple[str, Any]] = {}  # env -> (stage, tqdm bar)
        self.slots: dict[str, int] = {}

    def __call__(self, env: str, stage: str, done: int, total: int, finished: bool) -> None:
        if env not in self.slots:
            used = set(self.slots.values())
            self.slots[env] = next(i for i in range(len(used) + 1) if i not in used)
        current = self.bars.get(env)
        if current is None or current[0] != stage:
            if current is not None:
                current[1].close()
            unit = "file" if stage.startswith("hash") else "frame"
            bar = self._tqdm(
                total=total,
                desc=f"{env}: {stage}",
                unit=unit,
                file=sys.stderr,
                position=self.slots[env],
                leave=False,
                disable=None,
                dynamic_ncols=True,
            )
            self.bars[env] = (stage, bar)
            current = self.bars[env]
        bar = current[1]
        bar.n = done
        bar.refresh()

    def release(self, env: str) -> None:
        if env in self.bars:
            self.bars.pop(env)[1].close()
        self.slots.pop(env, None)


def _line(r: EnvResult) -> str:
    from ipmap.project import FAILED

    text = f"  {r.name:<24} {r.status:<9} {r.seconds:7.1f} s"
    if r.status == FAILED:
        return f"{text}  {r.error}"
    m, e = r.summary.get("map"), r.summary.get("export")
    parts = []
    if m:
        parts.append(f"map {m.get('grid_cells', '?')} cells")
    if e:
        parts.append(f"{e['frames']} frames, {e['samples_train']}+{e['samples_val']} samples")
    return f"{text}  {'; '.join(parts)}" if parts else text


@click.command("build", short_help="Every environment of a project file, in parallel.")
@click.argument("project_file", type=click.Path(path_type=Path, dir_okay=False))
@click.option(
    "-j",
    "--jobs",
    type=int,
    default=None,
    help="Environments built at once (default: the number of cores).",
)
@click.option(
    "--only",
    multiple=True,
    metavar="NAME",
    help="Build only these environments (repeat, or separate with commas); the "
    "others keep their place in the dataset.",
)
@click.option(
    "--backend",
    type=click.Choice(BACKENDS),
    default="local",
    show_default=True,
    help="local: worker processes; inline: this process, one at a time; ray: Ray "
    "tasks (pip install 'ipmap[ray]').",
)
@click.option("--address", help="Ray cluster address (default: start a local Ray instance).")
@click.option("--force", is_flag=True, help="Rebuild even what is up to date.")
@click.option(
    "--dry-run",
    is_flag=True,
    help="Only say which environments are out of date and why (exit 1 if any).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the build report as JSON.")
@handle_errors
def build_cmd(project_file, jobs, only, backend, address, force, dry_run, as_json):
    """Build every environment of PROJECT_FILE (YAML) and export them into one dataset,
    skipping environments whose inputs and settings did not change. Exit status 1 when any
    environment failed."""
    from ipmap.project import build_project, load_project
    from ipmap.project.build import check_dataset_owner, plan_project

    project = load_project(project_file)
    names = [n.strip() for item in only for n in item.split(",") if n.strip()]
    for n in names:
        project.env(n)  # an unknown name fails before anything starts
    check_dataset_owner(project)
    if dry_run:
        plan = plan_project(project, names or None, force)
        if as_json:
            click.echo(json.dumps({"out_of_date": plan}, indent=1))
        else:
            for name, why in plan.items():
                click.echo(f"  {name:<24} {why or 'up to date'}")
        sys.exit(1 if any(plan.values()) else 0)
    jobs = jobs or default_jobs()
    bars = ProjectProgress()

    def on_result(r: EnvResult) -> None:
        bars.release(r.name)
        if not as_json:
            click.echo(_line(r))

    def on_start() -> None:  # once the folders are locked: a refusal stays one line
        if not as_json:
            n = len(names) or len(project.environments)
            click.echo(f"{project.path.name}: {n} environment(s), backend {backend}, jobs {jobs}")

    report = build_project(
        project,
        jobs=jobs,
        only=names or None,
        backend=backend,
        address=address,
        force=force,
        on_progress=bars,
        on_result=on_result,
        on_start=on_start,
    )
    if as_json:
        click.echo(json.dumps(report.as_dict(), indent=1, default=str))
    else:
        counts = ", ".join(f"{v} {k}" for k, v in sorted(report.counts().items()))
        click.echo(f"{counts} in {report.seconds:.1f} s")
        for r in report.results:
            if not r.ok:
                click.echo(f"failed: {r.name}: {r.error}")
        if report.dataset:
            click.echo(
                f"dataset: {report.dataset} ({len(report.dataset_environments)} "
                f"environment(s): {', '.join(report.dataset_environments)})"
            )
        elif project.dataset_dir is not None:
            click.echo("dataset: not written (no environment succeeded)")
        click.echo(f"maps: {project.maps_dir}; report: {project.report_path}")
    if not report.ok:
        sys.exit(1)
