"""ipmap deletes or replaces only what it wrote, never through a link, and loses nothing to a
kill, a second writer or another source's cached cloud (issue 16, "Deletes or loses data")."""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import select
import shutil
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from ipmap.cache import file_sha256
from ipmap.config import ExportConfig
from ipmap.dataset import export_dataset, validate
from tests.support import ROOT, assert_clean_error, run_cli, tiny_train_args

CFG = ExportConfig(segment_frames=5, shard_frames=16)
EXPORT = {"segment_frames": 5, "shard_frames": 16, "image_size": [36, 64]}


@pytest.fixture(scope="module")
def dataset(demo_scene, scene_map, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("safeds") / "ds"
    export_dataset(demo_scene, scene_map, out, cfg=replace(CFG, env_name="a"))
    return out


def _copy(folder: Path, tmp_path: Path, name: str = "ds") -> Path:
    shutil.copytree(folder, tmp_path / name, symlinks=True)
    return tmp_path / name


def write_project(folder: Path, scene: Path, seed: int = 0, **keys) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "project.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                **keys,
                "defaults": {"resolution": 0.1, "export": {**EXPORT, "seed": seed}},
                "environments": [{"name": "g", "input": str(scene)}],
            }
        )
    )
    return path


@pytest.fixture(scope="module")
def project_build(demo_scene, tmp_path_factory) -> Path:
    """A built project (one environment, 'g') whose file now asks for another export seed:
    the next build re-exports 'g' and replaces it in the dataset, the map unchanged."""
    folder = tmp_path_factory.mktemp("safeproj") / "p"
    path = write_project(folder, demo_scene)
    r = run_cli("build", path, "--backend", "inline")
    assert r.exit_code == 0, r.output
    write_project(folder, demo_scene, seed=1)
    return folder


def _summary(result) -> dict:
    assert result.exit_code == 0, result.output
    return json.loads(result.output[result.output.index("{") :])


# -- R: a folder ipmap did not write is never replaced --------------------------------------


def test_iplanner_out_never_replaces_a_folder_ipmap_did_not_write(demo_scene, tmp_path):
    v2 = tmp_path / "v2"
    (v2 / "sub").mkdir(parents=True)
    (v2 / "thesis.tex").write_text("x")
    args = ("build-cost-map", demo_scene, "-o", tmp_path / "m", "--resolution", "0.1")
    assert_clean_error(run_cli(*args, "--iplanner-out", v2), str(v2), "--overwrite")
    assert_clean_error(
        run_cli(*args, "--iplanner-out", v2, "--overwrite"), str(v2), "did not write"
    )
    assert (v2 / "thesis.tex").read_text() == "x" and (v2 / "sub").is_dir()
    assert not (tmp_path / "m").exists()  # refused before anything was written

    ip = tmp_path / "ip"
    assert run_cli(*args, "--iplanner-out", ip).exit_code == 0
    assert_clean_error(run_cli(*args, "--iplanner-out", ip), "already exists", "--overwrite")
    r = run_cli(*args, "--iplanner-out", ip, "--overwrite")
    assert r.exit_code == 0, r.output
    assert len(list((ip / "depth").iterdir())) == 40
    (ip / "notes.txt").write_text("mine")
    assert_clean_error(
        run_cli(*args, "--iplanner-out", ip, "--overwrite"), "notes.txt", "did not write"
    )
    assert (ip / "notes.txt").read_text() == "mine" and (ip / "depth").is_dir()
    assert_clean_error(run_cli(*args, "--iplanner-out", tmp_path / "m" / "ip"), "map folder")


def test_a_map_is_never_written_into_a_folder_that_is_not_a_map(demo_scene, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "cloud.ply").write_bytes(b"my own scan")
    r = run_cli("build-cost-map", demo_scene, "-o", mine, "--resolution", "0.1")
    assert_clean_error(r, str(mine), "not an ipmap map folder")
    assert (mine / "cloud.ply").read_bytes() == b"my own scan"
    assert sorted(os.listdir(mine)) == ["cloud.ply"]


def test_a_map_build_killed_at_any_point_leaves_a_folder_the_next_run_takes_over(
    demo_scene, tmp_path
):
    """Found by a probe: a build killed (kill -9: no clean-up) after it wrote cloud.ply into
    the folder it made, and before its owner record, left a folder every later run refused as
    not ipmap's. The folder is claimed before any map file is written: killed before each of
    its file system changes in turn, the next run builds the map there."""
    from ipmap.maps.build import MapConfig
    from ipmap.maps.cost_models import CostConfig
    from ipmap.maps.costmap import CostMap
    from ipmap.pipeline import build_map

    cfg = MapConfig(cost=CostConfig(resolution_m=0.2))
    for k in range(40):
        out = tmp_path / f"m{k}"
        status = _killed_at(
            k, build_map, demo_scene, out, None, None, cfg, watch=lambda p, o=str(out): o in p
        )
        if status == 0:
            break
        assert status == 137, status
        build_map(demo_scene, out, None, None, cfg)  # takes the half-built folder over
        assert CostMap.load(out / "map.h5").layer("cost").size > 0
    assert k > 3, "the build finished before it was killed"


def test_an_unreadable_source_leaves_no_output_folder(scene_map, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_clean_error(run_cli("build-cost-map", empty, "-o", tmp_path / "m"), str(empty))
    assert not (tmp_path / "m").exists()
    r = run_cli("export-dataset", empty, "--map", scene_map, "-o", tmp_path / "d")
    assert_clean_error(r, str(empty))
    assert not (tmp_path / "d").exists()


# -- O, S: a project writes only into its own, separate folders ------------------------------


def test_a_project_dataset_that_is_not_an_ipmap_dataset_is_refused(demo_scene, scene_map, tmp_path):
    ds = tmp_path / "photos"
    (ds / "envs" / "photos").mkdir(parents=True)
    (ds / "envs" / "photos" / "1.jpg").write_bytes(b"jpg")
    path = write_project(tmp_path, demo_scene, dataset=str(ds))
    assert_clean_error(
        run_cli("build", path, "--backend", "inline"), str(ds), "not an ipmap dataset"
    )
    r = run_cli("export-dataset", demo_scene, "--map", scene_map, "-o", ds)
    assert_clean_error(r, str(ds), "not an ipmap dataset")
    assert (ds / "envs" / "photos" / "1.jpg").read_bytes() == b"jpg"
    assert sorted(p.name for p in ds.rglob("*")) == ["1.jpg", "envs", "photos"]


@pytest.mark.parametrize(
    "keys",
    [
        {"maps": "build/dataset/envs"},
        {"maps": "build/dataset"},
        {"dataset": "build/maps/all"},
        {"dataset": "build/maps"},
    ],
)
def test_overlapping_maps_and_dataset_folders_are_refused(demo_scene, tmp_path, keys):
    path = write_project(tmp_path, demo_scene, **keys)
    assert_clean_error(
        run_cli("build", path, "--backend", "inline"), "overlap", "maps:", "dataset:"
    )
    assert not (tmp_path / "build").exists()


# -- P, Q: never through a link ---------------------------------------------------------------


def test_build_force_never_deletes_through_a_linked_envs(project_build, tmp_path):
    proj = _copy(project_build, tmp_path, "p")
    ds = proj / "build" / "dataset"
    outside = tmp_path / "outside"
    shutil.move(ds / "envs", outside)
    (outside / "precious").mkdir()
    (outside / "precious" / "f").write_text("keep")
    (ds / "envs").symlink_to(outside)
    r = run_cli("build", proj / "project.yaml", "--force", "--backend", "inline")
    assert_clean_error(r, str(ds / "envs"), "symbolic link")
    assert (outside / "precious" / "f").read_text() == "keep"
    assert sorted(os.listdir(outside)) == ["g", "precious"]


def test_a_build_deletes_only_environments_its_manifest_listed(project_build, tmp_path):
    proj = _copy(project_build, tmp_path, "p")
    envs = proj / "build" / "dataset" / "envs"
    (envs / "photos").mkdir()
    (envs / "photos" / "1.jpg").write_bytes(b"jpg")
    r = run_cli("build", proj / "project.yaml", "--force", "--backend", "inline")
    assert r.exit_code == 0, r.output
    assert (envs / "photos" / "1.jpg").read_bytes() == b"jpg"
    assert sorted(os.listdir(envs)) == ["g", "photos"]


def test_export_overwrite_refuses_an_environment_folder_holding_other_files(
    demo_scene, scene_map, dataset, tmp_path
):
    ds = _copy(dataset, tmp_path)
    (ds / "envs" / "a" / "notes.txt").write_text("mine")
    r = run_cli(
        "export-dataset", demo_scene, "--map", scene_map, "-o", ds, "--env-name", "a", "--overwrite"
    )
    assert_clean_error(r, "notes.txt", "did not write")
    assert (ds / "envs" / "a" / "notes.txt").read_text() == "mine"
    assert _leftovers(ds) == []


def test_export_never_deletes_through_a_linked_envs(demo_scene, scene_map, dataset, tmp_path):
    ds = _copy(dataset, tmp_path)
    outside = tmp_path / "outside"
    shutil.move(ds / "envs", outside)
    (outside / ".photos.tmp1").mkdir()
    (outside / ".photos.tmp1" / "f").write_text("keep")
    (ds / "envs").symlink_to(outside)
    r = run_cli("export-dataset", demo_scene, "--map", scene_map, "-o", ds, "--env-name", "b")
    assert_clean_error(r, str(ds / "envs"), "symbolic link")
    assert (outside / ".photos.tmp1" / "f").read_text() == "keep"
    assert sorted(os.listdir(outside)) == [".photos.tmp1", "a"]


def test_a_lock_file_planted_as_a_link_writes_nothing_outside(
    demo_scene, scene_map, dataset, tmp_path
):
    ds = _copy(dataset, tmp_path)
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    (ds / ".ipmap.lock").symlink_to(victim)
    r = run_cli("export-dataset", demo_scene, "--map", scene_map, "-o", ds, "--env-name", "b")
    assert_clean_error(r, ".ipmap.lock")
    assert victim.read_text() == "keep"


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_folder_swap_killed_between_its_renames_is_put_back(tmp_path):
    from ipmap.atomic import AtomicFolder, recover_siblings, write_owner

    out = tmp_path / "nested" / "out"
    out.mkdir(parents=True)
    (out / "f").write_text("old")
    write_owner(out, "folder")
    dead = _dead_pid()
    os.rename(out, out.with_name(f".out.old{dead}"))  # killed here: the old one aside,
    (out.with_name(f".out.tmp{dead}")).mkdir()  # the new one not yet renamed in
    recover_siblings(out)
    assert (out / "f").read_text() == "old"
    assert sorted(os.listdir(out.parent)) == ["out"]
    with AtomicFolder(out) as tmp:
        (tmp / "g").write_text("new")
    assert sorted(os.listdir(out)) == [".ipmap-owned.json", "g"]
    # A failure leaves neither a temporary folder nor the empty parents it created.
    with pytest.raises(RuntimeError), AtomicFolder(tmp_path / "a" / "b" / "out") as tmp:
        raise RuntimeError
    assert not (tmp_path / "a").exists()


# -- T, U: a kill at any point loses no environment -------------------------------------------


def _dataset_paths(p: str) -> bool:
    return "/envs/" in p or p.endswith("/envs") or "manifest.json" in p


def _killed_at(k: int, target, *args, watch=_dataset_paths) -> int:
    """Run ``target(*args)`` in a forked child that dies like kill -9 (``os._exit``, no
    clean-up) just before its ``k``-th change of the file system once it touches a path
    ``watch`` picks (default: the dataset's environments or manifest). Exit status: 0 when it
    ran to the end."""
    ctx = mp.get_context("fork")
    proc = ctx.Process(target=_child, args=(k, target, args, watch))
    proc.start()
    proc.join()
    return proc.exitcode


def _child(k: int, target, args, watch) -> None:
    count = [0]
    armed = [False]

    def wrap(fn):
        def inner(*a, **kw):
            paths = [str(x) for x in a if isinstance(x, str | os.PathLike)]
            if any(watch(p) for p in paths):
                armed[0] = True
            if armed[0]:
                if count[0] == k:
                    os._exit(137)
                count[0] += 1
            return fn(*a, **kw)

        return inner

    for name in ("rename", "replace", "unlink", "rmdir"):
        setattr(os, name, wrap(getattr(os, name)))
    shutil.rmtree = wrap(shutil.rmtree)
    try:
        target(*args)
    except BaseException as exc:  # a bug: report it as a failure, not as a kill
        print(f"child failed: {exc!r}", file=sys.stderr)
        os._exit(3)
    os._exit(0)


def _complete_copies(ds: Path, name: str) -> list[str]:
    """Folders (the environment's own or a copy renamed aside) that hold the environment the
    manifest lists, every file with its recorded checksum."""
    entry = next(
        e
        for e in json.loads((ds / "manifest.json").read_text())["environments"]
        if e["name"] == name
    )
    out = []
    for folder in sorted((ds / "envs").iterdir()):
        if folder.name != name and not folder.name.startswith(f".{name}."):
            continue
        env, shards = folder / "env.h5", [folder / Path(s["file"]).name for s in entry["shards"]]
        if (
            env.is_file()
            and file_sha256(env) == entry["env_sha256"]
            and all(
                p.is_file() and file_sha256(p) == s["sha256"]
                for p, s in zip(shards, entry["shards"], strict=True)
            )
        ):
            out.append(folder.name)
    return out


def _leftovers(ds: Path) -> list[str]:
    return sorted(
        str(p.relative_to(ds))
        for p in ds.rglob("*")
        if p.name.startswith(".") and p.name != ".ipmap-owned.json"
    )


def _every_kill_point(template: Path, tmp_path: Path, ds_of, name: str, target) -> None:
    old_sha = json.loads((ds_of(template) / "manifest.json").read_text())["environments"][0][
        "env_sha256"
    ]
    runs = []
    for k in range(100):  # first: at no kill point is the environment lost
        work = tmp_path / f"k{k}"
        shutil.copytree(template, work)
        status = _killed_at(k, target, work)
        assert status in (0, 137), f"kill point {k}: the run failed ({status})"
        assert _complete_copies(ds_of(work), name), f"kill point {k}: no complete copy of {name}"
        runs.append(ds_of(work))
        if status == 0:
            break
    from ipmap.dataset.writer import open_dataset

    shas = set()
    for k, ds in enumerate(runs):  # then: the next run puts everything back in line
        with open_dataset(ds):
            pass
        assert validate(ds)[0] == [], k
        assert _complete_copies(ds, name) == [name], k
        assert _leftovers(ds) == [], k
        shas.add(json.loads((ds / "manifest.json").read_text())["environments"][0]["env_sha256"])
    # Killed at many points, and the old environment as well as the new one came out.
    assert len(runs) > 5 and old_sha in shas and len(shas) >= 2, (len(runs), shas)


def test_kill_during_export_overwrite_keeps_one_complete_environment(
    demo_scene, scene_map, dataset, tmp_path
):
    def overwrite(work: Path) -> None:
        export_dataset(
            demo_scene,
            scene_map,
            work / "ds",
            cfg=replace(CFG, env_name="a", overwrite=True, seed=1, shard_frames=12),
        )

    template = _copy(dataset, tmp_path / "template")
    _every_kill_point(template.parent, tmp_path, lambda w: w / "ds", "a", overwrite)


def _build(work: Path) -> None:
    from ipmap.project import build_project, load_project

    report = build_project(load_project(work / "project.yaml"), backend="inline")
    assert report.ok


def test_kill_during_build_commit_keeps_one_complete_environment(project_build, tmp_path):
    _every_kill_point(project_build, tmp_path, lambda w: w / "build" / "dataset", "g", _build)


def test_a_rerun_clears_temporary_manifests_and_staging(demo_scene, scene_map, dataset, tmp_path):
    ds = _copy(dataset, tmp_path)
    (ds / ".manifest.json.tmp99999999").write_text("{")
    (ds / ".staging" / ".b.tmp99999999").mkdir(parents=True)
    export_dataset(demo_scene, scene_map, ds, cfg=replace(CFG, env_name="b"))
    assert _leftovers(ds) == []
    assert validate(ds)[0] == []


# -- W: one writer at a time -------------------------------------------------------------------


def _hold_lock(root: Path, conn) -> None:
    from ipmap.atomic import DirLock

    with DirLock(root, "dataset"):
        conn.send("locked")
        conn.recv()  # until the test kills this process


@contextlib.contextmanager
def _lock_held_elsewhere(folder: Path):
    """Another process holds ``folder``'s lock while the block runs (its pid is yielded);
    it is then killed holding it, so the lock file stays behind."""
    ours, theirs = mp.get_context("fork").Pipe()
    holder = mp.get_context("fork").Process(target=_hold_lock, args=(folder, theirs))
    holder.start()
    theirs.close()
    try:
        assert ours.poll(60) and ours.recv() == "locked"
        yield holder.pid
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.join()


def test_a_second_writer_is_refused_and_a_dead_holders_lock_taken_over(
    demo_scene, scene_map, dataset, tmp_path
):
    ds = _copy(dataset, tmp_path)
    with _lock_held_elsewhere(ds) as pid:
        before = (ds / "manifest.json").read_bytes()
        r = run_cli("export-dataset", demo_scene, "--map", scene_map, "-o", ds, "--env-name", "b")
        assert_clean_error(r, str(ds), f"in use by pid {pid}")
        assert (ds / "manifest.json").read_bytes() == before
    assert (ds / ".ipmap.lock").read_text().strip() == str(pid)
    r = run_cli("export-dataset", demo_scene, "--map", scene_map, "-o", ds, "--env-name", "b")
    assert r.exit_code == 0, r.output
    names = [e["name"] for e in json.loads((ds / "manifest.json").read_text())["environments"]]
    assert names == ["a", "b"]
    assert not (ds / ".ipmap.lock").exists()
    assert validate(ds)[0] == []


def test_a_second_build_of_a_project_is_refused(project_build, tmp_path):
    proj = _copy(project_build, tmp_path, "p")
    with _lock_held_elsewhere(proj / "build" / "maps"):
        r = run_cli("build", proj / "project.yaml", "--backend", "inline")
        assert_clean_error(r, "in use by pid")


# -- Y, Z: a cached cloud is reused only when it is this source's ------------------------------


def test_a_cloud_from_another_source_is_never_reused(demo_scene, tmp_path):
    from ipmap.formats.ply import write_ply

    m = tmp_path / "m"
    args = ("build-cost-map", demo_scene, "-o", m, "--resolution", "0.1", "--json")
    first = _summary(run_cli(*args))["fusion"]
    assert first["reused"] is False
    n = first["voxels"]
    assert _summary(run_cli(*args))["fusion"] == {"reused": True, "points": n}

    other = tmp_path / "other.ply"
    rng = np.random.default_rng(0)
    write_ply(other, rng.uniform([-1, -1, 0], [1, 1, 0.5], (500, 3)))
    run_cli("build-cost-map", other, "-o", m, "--resolution", "0.1")  # ok or not: no matter
    again = _summary(run_cli(*args))["fusion"]
    assert again["reused"] is False and again["voxels"] == n

    # A run fusing another source, killed after its cloud was renamed in but before its
    # sidecar: the sidecar still describes (and fingerprints) the old cloud.
    side = json.loads((m / "cloud.ply.json").read_text())
    shutil.copyfile(other, m / "cloud.ply")
    assert json.loads((m / "cloud.ply.json").read_text()) == side
    again = _summary(run_cli(*args))["fusion"]
    assert again["reused"] is False and again["voxels"] == n


# -- train -o RUN ------------------------------------------------------------------------------


def test_train_refuses_an_existing_run_without_resume_or_overwrite(dataset, tmp_path):
    pytest.importorskip("torch")
    run = tmp_path / "run"
    (run / "previews").mkdir(parents=True)
    (run / "last.pt").write_bytes(b"old checkpoint")
    (run / "previews" / "epoch_007.png").write_bytes(b"old preview")
    (run / "notes.md").write_text("mine")
    args = (
        "train",
        dataset,
        "-o",
        run,
        *tiny_train_args(batch_size=4, max_steps=1),
    )
    assert_clean_error(run_cli(*args), str(run), "--resume", "--overwrite")
    assert (run / "last.pt").read_bytes() == b"old checkpoint"
    assert_clean_error(run_cli(*args, "--overwrite", "--resume"), "choose one")
    r = run_cli(*args, "--overwrite")
    assert r.exit_code == 0, r.output
    assert (run / "last.pt").read_bytes() != b"old checkpoint"
    assert not (run / "previews" / "epoch_007.png").exists()
    assert (run / "notes.md").read_text() == "mine"


# -- workers of a killed build ----------------------------------------------------------------


def _start_worker(w: int) -> None:
    code = (
        "import signal; from ipmap.project.backends import die_with_parent; "
        "die_with_parent(); print('ready', flush=True); signal.pause()"
    )
    worker = subprocess.Popen(
        [sys.executable, "-c", code],
        pass_fds=(w,),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    ready = worker.stdout.readline() == b"ready\n"
    os._exit(0 if ready else 1)  # the coordinator dies; the worker must follow


def test_a_worker_exits_when_its_coordinator_dies():
    r, w = os.pipe()
    proc = mp.get_context("fork").Process(target=_start_worker, args=(w,))
    proc.start()
    os.close(w)
    proc.join()
    try:
        assert proc.exitcode == 0, "the worker did not start"
        # The pipe reaches end-of-file once the last holder of its write end, the worker,
        # is gone.
        ready, _, _ = select.select([r], [], [], 60)
        assert ready and os.read(r, 1) == b"", "the worker outlived its coordinator"
    finally:
        os.close(r)


# -- map folders: only ipmap's own, one writer, nothing half-built left ------------------------


def _tree(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_a_users_map_h5_and_cloud_are_never_overwritten(scene_map, tmp_path):
    user = tmp_path / "U"
    user.mkdir()
    for name, text in (("map.h5", "mine"), ("cloud.ply", "mine"), ("thesis.tex", "t")):
        (user / name).write_text(text)
    before = _tree(user)
    r = run_cli("build-cost-map", scene_map / "cloud.ply", "-o", user)
    assert_clean_error(r, str(user), "not an ipmap map folder")
    assert _tree(user) == before
    # An owner record that does not list the user's file is not enough.
    from ipmap.atomic import write_owner

    write_owner(user, "map", ["preview.png"])
    r = run_cli("build-cost-map", scene_map / "cloud.ply", "-o", user)
    assert_clean_error(r, str(user), "not an ipmap map folder", "map.h5")
    assert (user / "map.h5").read_text() == "mine" and (user / "cloud.ply").read_text() == "mine"
    # A map folder this version wrote is rewritten in place.
    mine = _copy(scene_map, tmp_path, "m")
    (mine / "notes.txt").write_text("kept")
    r = run_cli("build-cost-map", scene_map / "cloud.ply", "-o", mine)
    assert r.exit_code == 0, r.output
    assert (mine / "notes.txt").read_text() == "kept"


def test_a_failed_environment_keeps_its_previous_copy_in_the_dataset(demo_scene, tmp_path):
    path = tmp_path / "p" / "project.yaml"
    path.parent.mkdir()
    path.write_text(
        yaml.safe_dump(
            {
                "defaults": {"resolution": 0.1, "export": EXPORT},
                "environments": [{"name": n, "input": str(demo_scene)} for n in ("a", "b")],
            }
        )
    )
    r = run_cli("build", path, "--backend", "inline")
    assert r.exit_code == 0, r.output
    ds = path.parent / "build" / "dataset"
    old = json.loads((ds / "manifest.json").read_text())["environments"][0]
    old_a = _tree(ds / "envs" / "a")
    (path.parent / "build" / "maps" / "a" / "notes.txt").write_text("mine")  # a now fails
    r = run_cli("build", path, "--force", "--backend", "inline")
    assert r.exit_code == 1, r.output
    report = json.loads((path.parent / "build" / "build-report.json").read_text())
    assert [e["status"] for e in report["environments"]] == ["failed", "built"]
    manifest = json.loads((ds / "manifest.json").read_text())
    assert [e["name"] for e in manifest["environments"]] == ["a", "b"]
    assert manifest["environments"][0] == old
    assert _tree(ds / "envs" / "a") == old_a
    assert validate(ds)[0] == []


def test_a_second_map_writer_is_refused(scene_map, tmp_path):
    m = _copy(scene_map, tmp_path, "m9")
    before = _tree(m)
    with _lock_held_elsewhere(m) as pid:
        r = run_cli("build-cost-map", scene_map / "cloud.ply", "-o", m, "--resolution", "0.2")
        assert_clean_error(r, str(m), f"in use by pid {pid}")
        assert {k: v for k, v in _tree(m).items() if k != ".ipmap.lock"} == before
    r = run_cli("build-cost-map", scene_map / "cloud.ply", "-o", m, "--resolution", "0.2")
    assert r.exit_code == 0, r.output
    assert not (m / ".ipmap.lock").exists()


def test_a_dataset_is_never_taken_for_a_map_or_run_folder(scene_map, dataset, tmp_path):
    ds = _copy(dataset, tmp_path)
    before = _tree(ds)
    r = run_cli("build-cost-map", scene_map / "cloud.ply", "-o", ds)
    assert_clean_error(r, str(ds), "not an ipmap map folder", "dataset")
    assert _tree(ds) == before
    pytest.importorskip("torch")
    args = tiny_train_args(batch_size=4, max_steps=1)
    r = run_cli("train", ds, "-o", ds, "--overwrite", *args)
    assert_clean_error(r, str(ds), "dataset")
    assert _tree(ds) == before
    m = _copy(scene_map, tmp_path, "m")
    assert_clean_error(run_cli("train", ds, "-o", m, *args), str(m), "map")


def test_a_map_build_failing_late_leaves_no_new_folder(scene_map, tmp_path, monkeypatch):
    import ipmap.pipeline
    from ipmap.pipeline import build_map

    def full(*_a, **_k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ipmap.pipeline, "write_png", full)
    out = tmp_path / "new" / "m"
    with pytest.raises(OSError, match="No space"):
        build_map(scene_map / "cloud.ply", out)
    assert not out.exists()
    assert sorted(os.listdir(tmp_path / "new")) == []
