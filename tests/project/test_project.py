"""Projects: many environments, content-hash skipping, process pool and Ray backends."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import yaml

from ipmap.dataset import validate
from ipmap.pipeline import map_sections
from ipmap.project import load_project
from ipmap.project.stamps import file_table, inputs_digest
from ipmap.sim.synth import write_demo_scene
from tests.support import assert_clean_error, run_cli

MAP_FILES = ("map.h5", "cloud.ply", "preview.png")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    """Three synthetic garages (different seeds); the third has a corrupt pose file."""
    root = tmp_path_factory.mktemp("scenes")
    for seed in (1, 2, 3):
        write_demo_scene(root / f"s{seed}", seed=seed, n_frames=30)
    (root / "s3" / "odom_ground_truth.txt").write_text("1 2 3\n")
    return root


def write_project(
    folder: Path, scenes: Path, garage2: dict | None = None, output: str = "build"
) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    project = {
        "output": output,
        "defaults": {
            "resolution": 0.1,
            "export": {
                "goals": "costmap",
                "image_size": [72, 128],
                "segment_frames": 10,
                "guard_frames": 2,
            },
        },
        "environments": [
            {"name": "garage1", "input": str(scenes / "s1")},
            {
                "name": "garage2",
                "input": str(scenes / "s2"),
                "terrain": "absolute",
                **(garage2 or {}),
            },
            {"name": "broken", "input": str(scenes / "s3")},
        ],
    }
    path = folder / "project.yaml"
    path.write_text(yaml.safe_dump(project, sort_keys=False))
    return path


def build(path: Path, *args: str):
    result = run_cli("build", path, "--json", *args)
    report = json.loads(result.output)
    return result, {e["name"]: e for e in report["environments"]}, report


def mtimes(folder: Path) -> dict[str, int]:
    return {
        str(p.relative_to(folder)): p.stat().st_mtime_ns
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.mark.slow
def test_project_builds_reports_failure_and_skips_what_did_not_change(tmp_path, scenes):
    path = write_project(tmp_path / "p", scenes)
    out = tmp_path / "p" / "build"
    result, envs, report = build(path, "--jobs", "2")
    assert result.exit_code == 1
    assert [envs[n]["status"] for n in ("garage1", "garage2", "broken")] == [
        "built",
        "built",
        "failed",
    ]
    assert "odom_ground_truth.txt:1" in envs["broken"]["error"]
    assert sorted(p.name for p in (out / "maps").iterdir()) == ["garage1", "garage2"]
    problems, summary = validate(out / "dataset")
    assert problems == []
    manifest = json.loads((out / "dataset" / "manifest.json").read_text())
    assert [e["name"] for e in manifest["environments"]] == ["garage1", "garage2"]
    assert manifest["project"]["path"] == str(path.resolve())
    assert not (out / "dataset" / ".staging").exists()
    assert json.loads((out / "build-report.json").read_text())["ok"] is False
    before = mtimes(out / "maps") | mtimes(out / "dataset")
    first = {n: (out / "maps" / "garage1" / n).read_bytes() for n in MAP_FILES}

    # Nothing changed: no map and no dataset file is written again.
    result, envs, _ = build(path)
    assert result.exit_code == 1
    assert envs["garage1"]["status"] == envs["garage2"]["status"] == "unchanged"
    assert mtimes(out / "maps") | mtimes(out / "dataset") == before

    # Only garage2's resolution changes: only garage2 is rebuilt (in this process).
    write_project(tmp_path / "p", scenes, garage2={"resolution": 0.2})
    dry = run_cli("build", path, "--dry-run", "--json")
    assert dry.exit_code == 1
    assert json.loads(dry.output)["out_of_date"] == {
        "garage1": None,
        "garage2": "fusion and map settings changed",
        "broken": "never built",
    }
    result, envs, _ = build(path, "--backend", "inline")
    assert envs["garage1"]["status"] == "unchanged"
    assert envs["garage2"]["status"] == "built"
    assert envs["garage2"]["summary"]["map"]["resolution_m"] == 0.2
    now = mtimes(out / "maps")
    assert all(now[k] == v for k, v in before.items() if k.startswith("garage1"))
    assert now["garage2/map.h5"] != before["garage2/map.h5"]
    problems, _ = validate(out / "dataset")
    assert problems == []

    # Touched but identical input: re-hashed, found unchanged; an edited one is rebuilt.
    odom = scenes / "s1" / "odom_ground_truth.txt"
    os.utime(odom, ns=(odom.stat().st_atime_ns, odom.stat().st_mtime_ns + 10**9))
    result, envs, _ = build(path, "--only", "garage1")
    assert list(envs) == ["garage1"] and envs["garage1"]["status"] == "unchanged"
    assert result.exit_code == 0
    manifest = json.loads((out / "dataset" / "manifest.json").read_text())
    assert [e["name"] for e in manifest["environments"]] == ["garage1", "garage2"]

    # --force rebuilds, and a rebuilt environment keeps the same bytes (reproducible).
    result, envs, _ = build(path, "--only", "garage1,garage2", "--force", "--jobs", "1")
    assert result.exit_code == 0
    assert envs["garage1"]["status"] == "built"
    for name in MAP_FILES:
        path_ = out / "maps" / "garage1" / name
        assert path_.stat().st_mtime_ns != before[f"garage1/{name}"]
        assert path_.read_bytes() == first[name], name
    assert validate(out / "dataset")[0] == []


@pytest.mark.slow
def test_changed_input_rebuilds_and_export_only_change_reexports(tmp_path, scenes):
    src = tmp_path / "s1"
    shutil.copytree(scenes / "s1", src)
    path = tmp_path / "project.yaml"
    spec = {"environments": [{"name": "g", "input": "s1", "resolution": 0.1}]}
    path.write_text(yaml.safe_dump(spec))
    result, envs, _ = build(path)
    assert result.exit_code == 0 and envs["g"]["status"] == "built"
    lines = (src / "odom_ground_truth.txt").read_text().splitlines()
    (src / "odom_ground_truth.txt").write_text("\n".join(lines[:-5]) + "\n")
    result, envs, _ = build(path)
    assert envs["g"]["status"] == "built"
    assert envs["g"]["summary"]["export"]["frames"] == len(lines) - 5
    spec["environments"][0]["export"] = {"val_fraction": 0.3}
    path.write_text(yaml.safe_dump(spec))
    result, envs, _ = build(path)
    assert envs["g"]["status"] == "exported"
    assert validate(tmp_path / "build" / "dataset")[0] == []


@pytest.mark.slow
def test_ray_backend_gives_the_same_maps_and_an_equivalent_manifest(tmp_path, scenes):
    pytest.importorskip("ray")
    local = write_project(tmp_path / "local", scenes)
    distributed = write_project(tmp_path / "ray", scenes)
    assert build(local, "--jobs", "2")[0].exit_code == 1
    result = run_cli("build", distributed, "--json", "--backend", "ray", "--jobs", "2")
    if result.exit_code == 2 and "ray: cannot connect" in result.output:
        pytest.skip(f"Ray cannot start a local instance on this machine: {result.output}")
    assert result.exit_code == 1
    envs = {e["name"]: e for e in json.loads(result.output)["environments"]}
    assert envs["broken"]["status"] == "failed"
    assert "odom_ground_truth.txt:1" in envs["broken"]["error"]
    for env in ("garage1", "garage2"):
        for name in MAP_FILES:
            a = (tmp_path / "local/build/maps" / env / name).read_bytes()
            b = (tmp_path / "ray/build/maps" / env / name).read_bytes()
            assert a == b, (env, name)

    def comparable(folder: Path) -> list[dict]:
        m = json.loads((folder / "build/dataset/manifest.json").read_text())
        return [
            {k: v for k, v in e.items() if k not in ("map", "env_sha256", "env_bytes", "bytes")}
            for e in m["environments"]
        ]

    # env.h5 records its map folder's path; everything else, shard checksums included, agrees.
    assert comparable(tmp_path / "local") == comparable(tmp_path / "ray")
    assert validate(tmp_path / "ray/build/dataset")[0] == []


def test_touched_file_keeps_its_hash_and_digest_ignores_the_folder_location(tmp_path):
    a = tmp_path / "a"
    a.mkdir()
    (a / "x.txt").write_text("hello")
    t1 = file_table([a / "x.txt"])
    os.utime(a / "x.txt", ns=(0, 10**9))
    # The quick check hashes a touched file too: same content is unchanged (as for the build).
    assert file_table([a / "x.txt"], t1, hash_changed=False) is not None
    (a / "x.txt").write_text("hellO")
    assert file_table([a / "x.txt"], t1, hash_changed=False) is None
    (a / "x.txt").write_text("hello")
    t2 = file_table([a / "x.txt"], t1)
    assert list(t2.values())[0][2] == list(t1.values())[0][2]
    shutil.copytree(a, tmp_path / "b")
    t3 = file_table([tmp_path / "b" / "x.txt"])
    assert inputs_digest(t1, [a]) == inputs_digest(t3, [tmp_path / "b"])
    (tmp_path / "b" / "x.txt").write_text("hellO")
    t4 = file_table([tmp_path / "b" / "x.txt"], t3)
    assert inputs_digest(t4, [tmp_path / "b"]) != inputs_digest(t1, [a])


def test_settings_resolve_defaults_sections_and_short_names(tmp_path, scenes):
    path = tmp_path / "p.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "defaults": {
                    "resolution": 0.1,
                    "stride": 2,
                    "terrain": {"obstacle_height_m": 0.3},
                    "export": {"goals": "costmap"},
                },
                "environments": [
                    {
                        "name": "a",
                        "input": str(scenes / "s1"),
                        "terrain": "absolute",
                        "source": {"max_frames": 10},
                        "cost": {"robot_radius_m": 0.4},
                    },
                    {
                        "name": "b",
                        "input": str(scenes / "s2"),
                        "voxel_size": 0.04,
                        "extrinsic": "ext.txt",
                    },
                ],
            }
        )
    )
    project = load_project(path)
    a, b = project.environments
    assert (
        a.map.cost.resolution_m,
        a.map.terrain.mode,
        a.map.terrain.obstacle_height_m,
        a.map.cost.robot_radius_m,
    ) == (0.1, "absolute", 0.3, 0.4)
    assert (a.source.stride, a.source.max_frames) == (2, 10)
    assert a.fusion.voxel_size_m == 0.1 and b.fusion.voxel_size_m == 0.04
    assert b.map.terrain.mode == "relative" and b.export.goals == "costmap"
    assert b.source.extrinsic == str(tmp_path / "ext.txt")
    assert project.dataset_dir == tmp_path / "build" / "dataset"
    sections, rest = map_sections({"terrain": "absolute", "esdf_3d": True, "x": 1}, "here")
    assert sections["terrain"] == {"mode": "absolute"} and sections["map"] == {"esdf_3d": True}
    assert rest == {"x": 1}


@pytest.mark.parametrize(
    "project, fragment",
    [
        ({"environments": []}, "non-empty list"),
        ({"environment": []}, "unknown key 'environment'"),
        ({"environments": [{"name": "a"}]}, "needs an 'input'"),
        (
            {"environments": [{"name": "a", "input": "x"}, {"name": "a", "input": "y"}]},
            "'a' appears twice",
        ),
        (
            {"environments": [{"name": "a", "input": "x", "resolutoin": 0.1}]},
            "environments[0] (a): unknown setting 'resolutoin'",
        ),
        (
            {"environments": [{"name": "a", "input": "x", "resolution": "fine"}]},
            "option 'resolution_m' must be float",
        ),
        (
            {"environments": [{"name": "a", "input": "x", "export": {"format": "iplanner"}}]},
            "decided by the project",
        ),
        ({"environments": [{"name": "a b", "input": "x"}]}, "environment name 'a b'"),
        (
            {"defaults": {"input": "x"}, "environments": [{"name": "a", "input": "x"}]},
            "belongs to each environment",
        ),
    ],
)
def test_bad_project_files_are_one_line_errors(tmp_path, project, fragment):
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(project))
    assert_clean_error(run_cli("build", path), str(path), fragment)


def test_a_dataset_made_by_export_dataset_is_not_taken_over(tmp_path, scenes, demo_scene):
    ds = tmp_path / "build" / "dataset"
    run_cli("build-cost-map", demo_scene, "-o", tmp_path / "m", "--resolution", "0.1")
    assert (
        run_cli(
            "export-dataset", demo_scene, "--map", tmp_path / "m", "-o", ds, "--image-size", "36x64"
        ).exit_code
        == 0
    )
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump({"environments": [{"name": "a", "input": str(scenes / "s1")}]}))
    assert_clean_error(run_cli("build", path), str(ds), "not made by a project build")


def test_unknown_only_name_and_missing_input(tmp_path, scenes):
    path = write_project(tmp_path, scenes)
    assert_clean_error(run_cli("build", path, "--only", "nope"), "no environment named 'nope'")
    path.write_text(yaml.safe_dump({"environments": [{"name": "a", "input": "missing"}]}))
    result, envs, _ = build(path)
    assert result.exit_code == 1
    assert "missing: no such file or folder" in envs["a"]["error"]
    assert not (tmp_path / "build" / "dataset").exists()


def test_a_worker_killed_mid_build_fails_only_its_environment(tmp_path, scenes):
    import multiprocessing
    import signal

    from ipmap.project.backends import run_local
    from ipmap.project.tasks import EnvTask

    path = tmp_path / "p.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "defaults": {"resolution": 0.1},
                "environments": [
                    {"name": "victim", "input": str(scenes / "s1")},
                    {"name": "survivor", "input": str(scenes / "s2")},
                ],
            }
        )
    )
    project = load_project(path)
    tasks = [EnvTask(e, tmp_path / "maps" / e.name, None) for e in project.environments]
    results = {}

    def on_progress(env, stage, done, total, finished):
        if env == "victim" and stage == "fuse":
            for child in multiprocessing.active_children():
                if child.name.startswith("ipmap-worker"):
                    os.kill(child.pid, signal.SIGKILL)

    run_local(tasks, on_progress, lambda r: results.setdefault(r.name, r), jobs=1)
    assert results["victim"].status == "failed"
    assert "killed by signal 9" in results["victim"].error
    assert results["survivor"].status == "built"
    assert (tmp_path / "maps" / "survivor" / "map.h5").is_file()
    assert not (tmp_path / "maps" / "victim").exists()


def test_example_project_file_loads():
    root = Path(__file__).resolve().parents[2]
    project = load_project(root / "examples" / "project.yaml")
    garage, classic = project.environments
    assert garage.inputs == classic.inputs == [root / "demo_out" / "scene"]
    assert classic.map.cost.model == "iplanner" and classic.map.terrain.mode == "absolute"
    assert classic.fusion.voxel_size_m == pytest.approx(0.045)  # iPlanner fuses at 0.9 x
    assert project.dataset_dir == root / "project_out" / "dataset"  # not in demo_out/


def test_dry_run_names_a_missing_input(tmp_path):
    path = write_project(tmp_path / "p", tmp_path / "no_scenes")
    dry = run_cli("build", path, "--dry-run", "--json")
    assert dry.exit_code == 1, dry.output
    reasons = json.loads(dry.output)["out_of_date"]
    assert all("not found" in r and "no_scenes" in r for r in reasons.values()), reasons
