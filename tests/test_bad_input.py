"""Hostile and damaged input (issue 16): every case is a one-line error naming the file and
field, nothing outside ipmap's own files is read, and no traceback, hang or crash."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from ipmap.cache import file_sha256
from ipmap.dataset import DatasetReader, validate
from ipmap.errors import InputError
from tests.support import ROOT, assert_clean_error, run_cli, tiny_train_args


@pytest.fixture(scope="module")
def dataset(demo_scene, scene_map, tmp_path_factory) -> Path:
    from ipmap.config import ExportConfig
    from ipmap.dataset import export_dataset

    out = tmp_path_factory.mktemp("badds") / "ds"
    export_dataset(
        demo_scene,
        scene_map,
        out,
        cfg=ExportConfig(segment_frames=5, shard_frames=16, env_name="garage"),
    )
    return out


def _copy(src: Path, tmp_path: Path, name: str = "ds") -> Path:
    out = tmp_path / name
    shutil.copytree(src, out)
    return out


def _manifest(ds: Path) -> dict:
    return json.loads((ds / "manifest.json").read_text())


def _write_manifest(ds: Path, m: dict) -> None:
    (ds / "manifest.json").write_text(json.dumps(m))


def _refuses_everywhere(ds: Path, tmp_path: Path, *fragments: str) -> None:
    """validate, info, render and the reader all refuse ``ds`` with one clean line."""
    problems, _ = validate(ds)
    assert problems and all(f in " ".join(problems) for f in fragments), problems
    r = run_cli("validate", ds)
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    assert_clean_error(run_cli("info", ds), *fragments)
    assert_clean_error(run_cli("render", ds, "-o", tmp_path / "x.png"), *fragments)
    with pytest.raises(InputError):
        DatasetReader(ds, split=None)


# -- L / M: manifest paths stay inside the dataset ----------------------------------------
@pytest.mark.parametrize(
    "case",
    ["dotdot_env", "absolute_shard", "symlinked_shard", "symlinked_envs", "symlinked_manifest"],
)
def test_manifest_paths_never_lead_outside(dataset, tmp_path, case):
    ds = _copy(dataset, tmp_path)
    secret = tmp_path / "secret"
    secret.mkdir()
    m = _manifest(ds)
    env = m["environments"][0]
    if case == "dotdot_env":
        shutil.copy(ds / env["env_file"], secret / "env.h5")
        env["env_file"] = "../secret/env.h5"
    elif case == "absolute_shard":
        shutil.copy(ds / env["shards"][0]["file"], secret / "s.h5")
        env["shards"][0]["file"] = str(secret / "s.h5")
    elif case == "symlinked_shard":
        shard = ds / env["shards"][0]["file"]
        shutil.move(shard, secret / "s.h5")
        shard.symlink_to(secret / "s.h5")
    elif case == "symlinked_envs":
        shutil.move(ds / "envs", secret / "envs")
        (ds / "envs").symlink_to(secret / "envs")
    else:
        shutil.move(ds / "manifest.json", secret / "manifest.json")
        (ds / "manifest.json").symlink_to(secret / "manifest.json")
    _write_manifest(ds, m)
    _refuses_everywhere(ds, tmp_path, "outside" if "symlinked" in case else "not a file of")


def test_export_never_replaces_a_symlinked_manifest(demo_scene, scene_map, dataset, tmp_path):
    ds = _copy(dataset, tmp_path)
    secret = tmp_path / "secret.json"
    shutil.move(ds / "manifest.json", secret)
    (ds / "manifest.json").symlink_to(secret)
    before = secret.read_bytes()
    r = run_cli(
        "export-dataset",
        demo_scene,
        "--map",
        scene_map,
        "-o",
        ds,
        "--env-name",
        "garage",
        "--overwrite",
    )
    assert_clean_error(r, "manifest.json", "link")
    assert (ds / "manifest.json").is_symlink() and secret.read_bytes() == before


# -- N: one name grammar --------------------------------------------------------------------
@pytest.mark.parametrize("name", ["nl\n", "../up", ".hidden", "a/b", "x" * 65, "", "tab\t"])
def test_environment_names_follow_one_grammar(demo_scene, scene_map, dataset, tmp_path, name):
    from ipmap.dataset.schema import check_env_name
    from ipmap.errors import ConfigError

    with pytest.raises(ConfigError, match="environment name"):
        check_env_name(name)
    if name:  # the CLI ...
        r = run_cli(
            "export-dataset",
            demo_scene,
            "--map",
            scene_map,
            "-o",
            tmp_path / "o",
            "--env-name",
            name,
        )
        assert_clean_error(r, "environment name")
        assert not (tmp_path / "o" / "envs").exists() or not any(
            (tmp_path / "o" / "envs").iterdir()
        )
    # ... a project file ...
    p = tmp_path / "p.yaml"
    p.write_text(yaml.safe_dump({"environments": [{"name": name, "input": str(demo_scene)}]}))
    assert_clean_error(run_cli("build", p, "--dry-run"), "environment name")
    # ... and a manifest.
    ds = _copy(dataset, tmp_path)
    m = _manifest(ds)
    m["environments"][0]["name"] = name
    _write_manifest(ds, m)
    _refuses_everywhere(ds, tmp_path, "environment name")


def test_good_names_pass():
    from ipmap.dataset.schema import check_env_name

    for name in ("garage", "Garage_2.v3-b", "a" * 64, "7scenes"):
        assert check_env_name(name) == name


# -- A / B / C: hand-edited map.h5 ---------------------------------------------------------
def _to_external_link(f, key: str, other: Path) -> None:
    """Moves dataset ``key`` of the open HDF5 file ``f`` to the file ``other`` and leaves an
    external link to it in its place."""
    with h5py.File(other, "w") as o:
        o["data"] = f[key][()]
    del f[key]
    f[key] = h5py.ExternalLink(str(other), "/data")


def _to_soft_link(f, key: str) -> None:
    """Moves dataset ``key`` beside itself and leaves a soft link to it in its place."""
    moved = key + "_moved"
    f[moved] = f[key][()]
    del f[key]
    f[key] = h5py.SoftLink("/" + moved)


def _edit_map(f: h5py.File, case: str) -> None:
    shape = tuple(int(v) for v in f.attrs["shape"])
    if case == "metadata_not_json":
        f.attrs["metadata"] = "{not json"
    elif case == "metadata_list":
        f.attrs["metadata"] = "[1, 2]"
    elif case == "shape_scalar":
        f.attrs["shape"] = 5
    elif case == "shape_wrong":
        f.attrs["shape"] = np.array([shape[0] + 1, shape[1]])
    elif case.startswith("resolution_"):
        f.attrs["resolution_m"] = {
            "resolution_abc": "abc",
            "resolution_0": 0.0,
            "resolution_neg": -0.1,
            "resolution_nan": float("nan"),
            "resolution_huge": 1e300,
            "resolution_tiny": 1e-9,
        }[case]
    elif case == "origin_nan":
        f.attrs["origin_xy"] = np.array([np.nan, 0.0])
    elif case == "origin_short":
        f.attrs["origin_xy"] = np.array([1.0])
    elif case == "layers_dataset":
        del f["layers"]
        f["layers"] = np.zeros(3)
    elif case == "cost_text":
        del f["layers/cost"]
        f["layers/cost"] = np.full(shape, b"a", dtype="S1")
    elif case == "cost_nan":
        f["layers/cost"][0, 0] = np.nan
    elif case == "cost_missing":
        del f["layers/cost"]
    elif case == "trajectory_1d":
        del f["trajectory_xyz"]
        f["trajectory_xyz"] = np.zeros(10)
    elif case == "origin_huge":
        f.attrs["origin_xy"] = np.array([1e300, 0.0])
    elif case == "schema_99":
        f.attrs["schema_version"] = 99
    elif case == "cost_external_link":
        _to_external_link(f, "layers/cost", Path(f.filename).parent.parent / "outside.h5")
    elif case == "cost_soft_link":
        _to_soft_link(f, "layers/cost")
    elif case == "cost_negative":
        f["layers/cost"][...] = -5.0
    elif case == "occupancy_float":
        del f["layers/occupancy"]
        f["layers/occupancy"] = np.full(shape, 0.5)
    elif case == "occupancy_code_7":
        f["layers/occupancy"][0, 0] = 7
    else:
        raise AssertionError(case)


MAP_CASES = {  # case -> the field the message must name
    "metadata_not_json": "metadata",
    "metadata_list": "metadata",
    "shape_scalar": "shape",
    "shape_wrong": "shape",
    "resolution_abc": "resolution_m",
    "resolution_0": "resolution_m",
    "resolution_neg": "resolution_m",
    "resolution_nan": "resolution_m",
    "origin_nan": "origin_xy",
    "origin_short": "origin_xy",
    "layers_dataset": "layers",
    "cost_text": "layers/cost",
    "cost_nan": "layers/cost",
    "cost_missing": "layers/cost",
    "trajectory_1d": "trajectory_xyz",
    "resolution_huge": "resolution_m",
    "resolution_tiny": "resolution_m",
    "origin_huge": "origin_xy",
    "schema_99": "schema_version",
    "cost_external_link": "layers/cost",
    "cost_soft_link": "layers/cost",
    "cost_negative": "layers/cost",
    "occupancy_float": "layers/occupancy",
    "occupancy_code_7": "layers/occupancy",
}


@pytest.mark.parametrize("case", sorted(MAP_CASES))
def test_hand_edited_map_is_one_line_error_everywhere(demo_scene, scene_map, tmp_path, case):
    m = tmp_path / "map"
    m.mkdir()
    shutil.copy(scene_map / "map.h5", m / "map.h5")
    shutil.copy(scene_map / "cloud.ply", m / "cloud.ply")
    with h5py.File(m / "map.h5", "r+") as f:
        _edit_map(f, case)
    field = MAP_CASES[case]
    r = run_cli("validate", m)
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    assert "map.h5" in r.output and field in r.output, r.output
    assert_clean_error(run_cli("info", m), "map.h5", field)
    assert_clean_error(
        run_cli("render", m, "-o", tmp_path / "r.png", "--trajectory"), "map.h5", field
    )
    r = run_cli("export-dataset", demo_scene, "--map", m, "-o", tmp_path / "ds")
    assert_clean_error(r, "map.h5", field)
    assert not (tmp_path / "ds" / "manifest.json").exists()


# -- D: malformed manifests ---------------------------------------------------------------
def _break_manifest(ds: Path, case: str) -> None:
    if case == "deep":
        (ds / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
        return
    m = _manifest(ds)
    env = m["environments"][0]
    if case == "nan":
        text = json.dumps(m).replace(f'"frames": {env["frames"]}', '"frames": NaN', 1)
        (ds / "manifest.json").write_text(text)
        return
    if case == "frames_text":
        env["frames"] = "abc"
    elif case == "env_file_null":
        env["env_file"] = None
    elif case == "env_file_int":
        env["env_file"] = 5
    elif case == "shard_file_null":
        env["shards"][0]["file"] = None
    elif case == "shards_text":
        env["shards"] = "x"
    elif case == "entries_junk":
        m["environments"] = [1, "x", None]
    elif case == "name_null":
        env["name"] = None
    elif case == "shard_frames_huge":
        env["shards"][0]["frames"] = 1e20
    elif case == "samples_text":
        env["samples"] = "many"
    elif case == "image_size_junk":
        env["image_size"] = ["a"]
    elif case == "goals_bogus":
        env["goals"] = "bogus"
    elif case == "goals_huge":
        env["goals"] = "x" * 5_000_000
    else:
        raise AssertionError(case)
    _write_manifest(ds, m)


@pytest.mark.parametrize(
    "case",
    [
        "deep",
        "nan",
        "frames_text",
        "env_file_null",
        "env_file_int",
        "shard_file_null",
        "shards_text",
        "entries_junk",
        "name_null",
        "shard_frames_huge",
        "samples_text",
        "image_size_junk",
        "goals_bogus",
        "goals_huge",
    ],
)
def test_malformed_manifest_is_one_line_error_everywhere(dataset, tmp_path, case):
    ds = _copy(dataset, tmp_path)
    _break_manifest(ds, case)
    _refuses_everywhere(ds, tmp_path, "manifest.json")
    pytest.importorskip("torch")
    r = run_cli("train", ds, "-o", tmp_path / "run", "--max-steps", "1", "--workers", "0")
    assert_clean_error(r, "manifest.json")


# -- E: damaged env.h5 with a fresh checksum ------------------------------------------------
@pytest.mark.parametrize(
    "case,field",
    [
        ("fx0", "fx"),
        ("no_base_kind", "base_kind"),
        ("goal_nan", "goal_world"),
        ("goals_other", "goals"),
        ("environment_other", "environment"),
        ("K_wrong", "camera/K"),
        ("map_external_link", "map/layers/cost"),
        ("samples_soft_link", "samples/goal_world"),
    ],
)
def test_damaged_environment_file_fails_validation(dataset, tmp_path, case, field):
    ds = _copy(dataset, tmp_path)
    env = ds / "envs" / "garage" / "env.h5"
    with h5py.File(env, "r+") as f:
        if case == "fx0":
            f["camera"].attrs["fx"] = 0.0
        elif case == "no_base_kind":
            del f.attrs["base_kind"]
        elif case == "goals_other":
            f.attrs["goals"] = "costmap" if f.attrs["goals"] == "iplanner" else "iplanner"
        elif case == "environment_other":
            f.attrs["environment"] = "office"
        elif case == "K_wrong":
            f["camera/K"][0, 0] = 2.0 * f["camera/K"][0, 0]
        elif case == "map_external_link":
            _to_external_link(f, "map/layers/cost", tmp_path / "outside.h5")
        elif case == "samples_soft_link":
            _to_soft_link(f, "samples/goal_world")
        else:
            f["samples/goal_world"][0, 0] = np.nan
    m = _manifest(ds)
    m["environments"][0]["env_sha256"] = file_sha256(env)
    m["environments"][0]["env_bytes"] = env.stat().st_size
    _write_manifest(ds, m)
    problems, _ = validate(ds)
    assert any(field in p and "env.h5" in p for p in problems), problems
    with pytest.raises(InputError, match=field):
        DatasetReader(ds, split=None)


@pytest.mark.parametrize("link", ["external", "soft"])
def test_linked_shard_depth_is_refused(dataset, tmp_path, link):
    ds = _copy(dataset, tmp_path)
    m = _manifest(ds)
    sh = m["environments"][0]["shards"][0]
    path = ds / sh["file"]
    with h5py.File(path, "r+") as f:
        depth = f["depth"][()]
        del f["depth"]
        if link == "external":
            other = tmp_path / "outside.h5"
            with h5py.File(other, "w") as o:
                o["depth"] = depth
            f["depth"] = h5py.ExternalLink(str(other), "/depth")
        else:
            f["zz"] = depth
            f["depth"] = h5py.SoftLink("/zz")
    sh["sha256"], sh["bytes"] = file_sha256(path), path.stat().st_size
    _write_manifest(ds, m)
    problems, _ = validate(ds)
    assert any("depth" in p and "link" in p and path.name in p for p in problems), problems
    reader = DatasetReader(ds, split=None)
    with pytest.raises(InputError, match="depth"):
        reader[0]


# -- V: an interrupted manifest write -------------------------------------------------------
def test_leftover_manifest_temp_is_flagged(dataset, tmp_path):
    ds = _copy(dataset, tmp_path)
    (ds / ".manifest.json.tmp4242").write_text("{")
    problems, _ = validate(ds)
    assert any(".manifest.json.tmp4242" in p for p in problems), problems


# -- F / G / H and the minor YAML items: configs and project files --------------------------
@pytest.mark.parametrize(
    "config,field",
    [
        ({"terrain": {"ground_quantile": 5}}, "ground_quantile"),
        ({"cost": {"inflation_m": 0}}, "inflation_m"),
        (
            {"cost": {"iplanner_outlier_neighbors": -5}, "cost_model": "iplanner"},
            "iplanner_outlier_neighbors",
        ),
        ({"robot_radius": -1}, "robot_radius_m"),
        ({"resolution": float("inf")}, "resolution_m"),
        ({"cost": {"resolution_m": 1e-9}}, "cost: resolution_m"),
        ({"fusion": {"min_points_per_voxel": 0}}, "min_points_per_voxel"),
    ],
)
def test_config_ranges_are_checked_up_front(demo_scene, tmp_path, config, field):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(config))
    r = run_cli("build-cost-map", demo_scene, "-o", tmp_path / "m", "--config", cfg)
    assert_clean_error(r, "c.yaml", field)
    assert not (tmp_path / "m" / "cloud.ply").exists()  # refused before any fusion


def test_zero_focal_length_names_the_intrinsics_file(demo_scene, tmp_path):
    src = _copy(demo_scene, tmp_path, "scene")
    intr = src / "depth_intrinsic.txt"
    text = intr.read_text()
    start = text.index(next(c for c in text if c.isdigit()))
    end = start + len(text[start:].split(",")[0].split()[0])
    intr.write_text(text[:start] + "0" + text[end:])  # fx = 0
    assert_clean_error(run_cli("info", src), "depth_intrinsic.txt", "focal")


def test_robot_radius_option_is_range_checked(demo_scene, tmp_path):
    r = run_cli("build-cost-map", demo_scene, "-o", tmp_path / "m", "--robot-radius", "-1")
    assert_clean_error(r, "--robot-radius must be a number >= 0, got -1")


#: One value that expands to 9^9 = 387 million strings ("billion laughs").
BOMB = (
    "[&a ["
    + ", ".join(["x"] * 9)
    + "], "
    + ", ".join(
        f"&{c} [{', '.join(['*' + p] * 9)}]" for p, c in zip("abcdefgh", "bcdefghi", strict=True)
    )
    + "]"
)


@pytest.mark.parametrize("where", ["config", "depth_topic", "extrinsic"])
def test_yaml_alias_bomb_is_refused_quickly(demo_scene, tmp_path, where):
    """9^9 = 387 million values once expanded: refused, not printed or hashed."""
    if where == "config":
        path = tmp_path / "c.yaml"
        path.write_text(f"cost: {{model: {BOMB}}}\n")
        r = run_cli("build-cost-map", demo_scene, "-o", tmp_path / "m", "--config", path)
    else:
        path = tmp_path / "p.yaml"
        path.write_text(f"environments:\n  - {{name: g, input: {demo_scene}, {where}: {BOMB}}}\n")
        r = run_cli("build", path, "--dry-run")
    line = assert_clean_error(r, path.name, "aliases")
    assert len(line) < 300


@pytest.mark.parametrize(
    "export,field",
    [
        ({"image_size": ["a", "b"]}, "image_size"),
        ({"image_size": [90.5, 160.2]}, "image_size"),
        ({"lookahead_frames": ["x"]}, "lookahead_frames"),
        ({"goal_distance_m": [1]}, "goal_distance_m"),
        ({"seed": -1}, "seed"),
    ],
)
def test_project_export_settings_are_checked_at_load(demo_scene, tmp_path, export, field):
    p = tmp_path / "p.yaml"
    p.write_text(
        yaml.safe_dump(
            {"environments": [{"name": "g", "input": str(demo_scene), "export": export}]}
        )
    )
    assert_clean_error(run_cli("build", p, "--dry-run"), "p.yaml", field)


def test_project_infinite_resolution_is_a_clean_error(demo_scene, tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text(f"environments:\n  - {{name: g, input: {demo_scene}, resolution: .inf}}\n")
    assert_clean_error(run_cli("build", p, "--dry-run"), "p.yaml", "resolution_m")


def test_duplicate_yaml_keys_are_refused_and_1e6_is_a_number(tmp_path):
    from ipmap.config import load_config_file
    from ipmap.errors import ConfigError

    p = tmp_path / "c.yaml"
    p.write_text("cost:\n  robot_radius_m: 0.3\n  robot_radius_m: 0.5\n")
    with pytest.raises(ConfigError, match="duplicate key 'robot_radius_m'"):
        load_config_file(p)
    p.write_text("a: 1e6\nb: -2.5E-3\nc: 1_000\nd: x1e6\n")
    assert load_config_file(p) == {"a": 1e6, "b": -2.5e-3, "c": 1000, "d": "x1e6"}


def test_bag_only_options_are_refused_for_a_folder(demo_scene):
    for opt, named in (
        (["--depth-topic", "/d"], "--depth-topic"),
        (["--pose-topic", "tf"], "--pose-topic"),
        (["--time-source", "log"], "--time-source log"),
        (["--sync-by", "log"], "--time-source log"),  # the old spelling
        (["--extrinsic", "0,0,0,0,0,0,1"], "--extrinsic"),
    ):
        assert_clean_error(run_cli("info", demo_scene, *opt), named, "ROS bags")


def test_out_of_memory_names_the_input(demo_scene, monkeypatch):
    import ipmap.inspect.info

    def boom(*_a, **_k):
        raise MemoryError

    monkeypatch.setattr(ipmap.inspect.info, "describe", boom)
    assert_clean_error(run_cli("info", demo_scene), str(demo_scene), "out of memory")


# -- K: options and output names -------------------------------------------------------------
def test_render_output_must_be_a_png_file(scene_map, tmp_path):
    assert_clean_error(run_cli("render", scene_map, "-o", tmp_path / "noext"), "PNG")
    (tmp_path / "folder").mkdir()
    assert_clean_error(run_cli("render", scene_map, "-o", tmp_path / "folder"), "folder")
    for opt in (["--pairs", "-5"], ["--max-px", "0"]):
        r = run_cli("render", scene_map, "-o", tmp_path / "x.png", *opt)
        assert r.exit_code == 2 and "Traceback" not in r.output and opt[0] in r.output


def test_export_seed_must_not_be_negative(demo_scene, scene_map, tmp_path):
    r = run_cli(
        "export-dataset", demo_scene, "--map", scene_map, "-o", tmp_path / "d", "--seed", "-1"
    )
    assert_clean_error(r, "seed")


# -- I / J: checkpoints and --resume --------------------------------------------------------
TRAIN_ARGS = tiny_train_args(batch_size=8, max_steps=2)


@pytest.fixture(scope="module")
def run_dir(dataset, tmp_path_factory) -> Path:
    pytest.importorskip("torch")
    run = tmp_path_factory.mktemp("run") / "run"
    r = run_cli("train", dataset, "-o", run, *TRAIN_ARGS)
    assert r.exit_code == 0, r.output
    return run


def _damage_checkpoint(path: Path, case: str) -> None:
    import torch

    state = torch.load(path, weights_only=True)
    if case == "empty":
        path.write_bytes(b"")
        return
    if case == "flipped_optimizer":
        data = bytearray(path.read_bytes())
        # Tensor records are stored in the order the pickle meets them: the model's first,
        # then the optimizer's moments, which fill the last two thirds of the file.
        at = int(len(data) * 0.8)
        data[at : at + 4096] = bytes(b ^ 0x5A for b in data[at : at + 4096])
        path.write_bytes(bytes(data))
        return
    kind, _, signed = case.partition("+")
    if kind == "a_list":
        state = [1, 2, 3]
    elif kind == "no_model":
        del state["model"]
    elif kind == "no_optimizer":
        del state["optimizer"]
    elif kind == "wrong_shapes":
        state["model"] = {k: torch.zeros(1) for k in state["model"]}
    elif kind == "optimizer_junk":
        state["optimizer"] = {"state": {}, "param_groups": [{"params": [10**6]}]}
    else:
        raise AssertionError(case)
    if signed:  # a consistent checksum: the content checks must still refuse it
        from ipmap.train.loop import state_digest

        state.pop("sha256", None)
        state["sha256"] = state_digest(state)
    torch.save(state, path)


CKPT_CASES = [
    "empty",
    "flipped_optimizer",
    "a_list",
    "no_model",
    "no_optimizer",
    "wrong_shapes",
    "no_model+signed",
    "no_optimizer+signed",
    "wrong_shapes+signed",
    "optimizer_junk+signed",
]


@pytest.mark.parametrize("case", CKPT_CASES)
def test_damaged_checkpoint_is_refused_by_predict_and_resume(dataset, run_dir, tmp_path, case):
    run = _copy(run_dir, tmp_path, "run")
    _damage_checkpoint(run / "last.pt", case)
    r = run_cli("predict", run, dataset, "--checkpoint", "last", "-o", tmp_path / "p.png")
    if case.startswith("optimizer_junk"):  # prediction needs only the model
        assert r.exit_code == 0, r.output
    else:
        assert_clean_error(r, "last.pt")
    r = run_cli("train", dataset, "-o", run, "--resume", "--max-steps", "4", "--epochs", "2")
    assert_clean_error(r, "last.pt")


@pytest.mark.parametrize("case", ["random_bytes", "random_zip", "pickled_object"])
def test_foreign_checkpoint_is_named_not_a_pytorch_checkpoint(dataset, run_dir, tmp_path, case):
    import torch

    run = _copy(run_dir, tmp_path, "run")
    ckpt = run / "last.pt"
    if case == "random_bytes":
        ckpt.write_bytes(np.random.default_rng(0).bytes(4096))
        want = "not a PyTorch checkpoint ("
    elif case == "random_zip":
        import zipfile

        with zipfile.ZipFile(ckpt, "w") as z:
            z.writestr("x/data.pkl", np.random.default_rng(1).bytes(512))
        want = "not a PyTorch checkpoint ("
    else:
        torch.save({"model": Path("/")}, ckpt)  # any object weights_only refuses
        want = "Python objects"
    r = run_cli("predict", run, dataset, "--checkpoint", "last", "-o", tmp_path / "p.png")
    assert_clean_error(r, "last.pt", want)
    assert "Weights only load failed" not in r.output, r.output


def test_best_checkpoint_that_is_a_folder_is_refused(dataset, run_dir, tmp_path):
    run = _copy(run_dir, tmp_path, "run")
    (run / "best.pt").unlink(missing_ok=True)
    (run / "best.pt").mkdir()
    r = run_cli("predict", run, dataset, "-o", tmp_path / "p.png")
    assert_clean_error(r, "best.pt", "not a file")
    assert not (tmp_path / "p.png").exists()


@pytest.mark.parametrize("edit", [{"epochs": "x"}, {"image_size": "big"}, {"lr": -1.0}])
def test_run_config_with_wrong_types_is_refused(dataset, run_dir, tmp_path, edit):
    run = _copy(run_dir, tmp_path, "run")
    cfg = json.loads((run / "config.json").read_text())
    cfg["train_config"].update(edit)
    (run / "config.json").write_text(json.dumps(cfg))
    r = run_cli("predict", run, dataset, "-o", tmp_path / "p.png")
    assert_clean_error(r, "config.json", next(iter(edit)))


def test_resume_keeps_the_runs_settings_and_refuses_contradictions(dataset, run_dir, tmp_path):
    run = _copy(run_dir, tmp_path, "run")
    r = run_cli("train", dataset, "-o", run, "--resume", "--encoder-width", "16")
    assert_clean_error(r, "--resume with --encoder-width 16")
    r = run_cli("train", dataset, "-o", run, "--resume", "--max-steps", "3", "--epochs", "2")
    assert r.exit_code == 0, r.output
    rec = json.loads((run / "config.json").read_text())["train_config"]
    assert rec["encoder_width"] == 8 and rec["image_size"] == [32, 48] and rec["max_steps"] == 3
    last = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()][-1]
    assert last["step"] == 3


def test_predict_output_must_be_a_png_file(dataset, run_dir, tmp_path):
    (tmp_path / "folder").mkdir()
    r = run_cli("predict", run_dir, dataset, "-o", tmp_path / "folder")
    assert_clean_error(r, "folder")


# -- X: a full disk --------------------------------------------------------------------------
def test_full_disk_while_saving_a_map_keeps_the_old_one(scene_map, tmp_path, monkeypatch):
    """Simulated ENOSPC (monkeypatched ``open`` of the map writer)."""
    import builtins

    import ipmap.maps.costmap

    out = tmp_path / "m"
    shutil.copytree(scene_map, out)
    before = (out / "map.h5").read_bytes()

    class Full:
        def __init__(self, *a, **k):
            self._f = builtins.open(*a, **k)  # noqa: SIM115 (closed in __exit__)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._f.close()

        def write(self, data):
            self._f.write(bytes(data)[:1000])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ipmap.maps.costmap, "open", Full, raising=False)
    r = run_cli("build-cost-map", out / "cloud.ply", "-o", out, "--resolution", "0.1")
    assert_clean_error(r, "no space left on device", "map.h5")
    assert (out / "map.h5").read_bytes() == before
    assert not [p.name for p in out.iterdir() if p.name.startswith(".") and p.name not in OWN]


# ipmap's own records, not leftovers: the owner list of what ipmap wrote in a folder.
OWN = {".ipmap-owned.json"}


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0:
        return False
    return (
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
        ).returncode
        == 0
    )


@pytest.mark.parametrize("command", ["export-dataset", "build-cost-map"])
def test_full_disk_on_a_real_small_filesystem(demo_scene, scene_map, dataset, tmp_path, command):
    """A tmpfs with room for the dataset and half a megabyte (needs root): one line with the
    path, exit 2 (no segfault), no temporary files left, and the dataset there still
    validates."""
    disk = tmp_path / "disk"
    used = sum(p.stat().st_size for p in dataset.rglob("*") if p.is_file())
    if not _tmpfs(disk, f"{used // 1024 + 512}k"):
        pytest.skip("needs root and a tmpfs mount")
    try:
        if command == "export-dataset":
            shutil.copytree(dataset, disk / "ds")
            args = [
                command,
                demo_scene,
                "--map",
                scene_map,
                "-o",
                disk / "ds",
                "--env-name",
                "second",
            ]
        else:
            args = [command, demo_scene, "-o", disk / "m"]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        r = subprocess.run(
            [sys.executable, "-m", "cli.main", *map(str, args)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )
        lines = [
            ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("RPly")
        ]  # Open3D's own complaints
        assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
        assert len(lines) == 1 and lines[0].startswith("error:"), lines
        assert "no space left on device" in lines[0].lower() or "disk full" in lines[0], lines
        leftovers = [str(p) for p in disk.rglob(".*") if p.name not in OWN]
        assert not leftovers, leftovers
        if command == "export-dataset":
            assert validate(disk / "ds")[0] == []
    finally:
        subprocess.run(["umount", str(disk)], check=False)


# -- extract and --dry-run ------------------------------------------------------------------
def test_extract_writes_plain_timestamps_that_the_folder_reader_uses(demo_scene, tmp_path):
    out = tmp_path / "x"
    r = run_cli("extract", demo_scene, "-o", out)
    assert r.exit_code == 0, r.output
    lines = (out / "timestamps.txt").read_text().split()
    assert [float(v) for v in lines] == list(range(40))  # plain numbers, not np.float64(...)
    (out / "timestamps.txt").write_text("".join(f"{1.7e9 + 0.5 * i!r}\n" for i in range(40)))
    info = json.loads(run_cli("info", out, "--json").output)
    assert info["time_span_s"] == 19.5
    assert not any("no timestamps" in n for n in info["notes"])
    (out / "timestamps.txt").write_text("1\n2\n")
    assert_clean_error(run_cli("info", out), "timestamps.txt", "2 timestamps for 40 frames")


def test_dry_run_agrees_with_the_build_after_a_touch(demo_scene, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(demo_scene, scene)
    p = tmp_path / "p.yaml"
    p.write_text(
        yaml.safe_dump(
            {
                "dataset": False,
                "defaults": {"resolution": 0.1},
                "environments": [{"name": "g", "input": str(scene)}],
            }
        )
    )
    assert run_cli("build", p).exit_code == 0
    os.utime(scene / "odom_ground_truth.txt", ns=(10**18, 10**18))
    r = run_cli("build", p, "--dry-run")
    assert r.exit_code == 0, r.output
    r = run_cli("build", p, "--json")
    assert json.loads(r.output)["environments"][0]["status"] == "unchanged"
    (scene / "odom_ground_truth.txt").write_text(
        (scene / "odom_ground_truth.txt").read_text().replace("0", "1", 1)
    )
    assert run_cli("build", p, "--dry-run").exit_code == 1


# -- truncated and damaged PLY clouds -------------------------------------------------------
def _ply(path: Path, fmt: str, n_declared: int, n_written: int, extra: str = "") -> None:
    head = (
        f"ply\nformat {fmt} 1.0\ncomment hostile\nelement vertex {n_declared}\n"
        f"property float x\nproperty float y\nproperty float z\n{extra}end_header\n"
    )
    pts = np.random.default_rng(0).uniform(-1, 1, (n_written, 3)).astype(np.float32)
    if fmt == "ascii":
        body = "".join(f"{x} {y} {z}\n" for x, y, z in pts).encode()
    else:
        body = pts.astype("<f4" if fmt == "binary_little_endian" else ">f4").tobytes()
    path.write_bytes(head.encode() + body)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
def test_truncated_ply_is_refused_before_open3d(tmp_path, fmt):
    from ipmap.formats.ply import read_ply

    p = tmp_path / "c.ply"
    _ply(p, fmt, 1000, 300)
    with pytest.raises(InputError, match=r"c\.ply: truncated \(300 of 1000 vertices\)"):
        read_ply(p)
    assert_clean_error(
        run_cli("build-cost-map", p, "-o", tmp_path / "m"),
        "c.ply",
        "truncated (300 of 1000 vertices)",
    )
    assert not (tmp_path / "m" / "map.h5").exists()
    _ply(p, fmt, 1000, 1000)  # the complete file reads
    assert read_ply(p).shape == (1000, 3)


def test_ply_with_some_non_finite_points_is_refused(tmp_path):
    from ipmap.formats.ply import read_ply, write_ply

    pts = np.random.default_rng(1).uniform(-1, 1, (50, 3))
    pts[[3, 7], 1] = [np.nan, np.inf]
    p = tmp_path / "c.ply"
    write_ply(p, pts)
    with pytest.raises(InputError, match=r"c\.ply: 2 of 50 points have non-finite"):
        read_ply(p)


def test_source_options_for_a_fused_cloud_are_refused(scene_map, tmp_path):
    r = run_cli("build-cost-map", scene_map / "cloud.ply", "-o", tmp_path / "m", "--stride", "3")
    assert_clean_error(r, "cloud.ply", "stride", "already fused")
    assert not (tmp_path / "m").exists()
    r = run_cli(
        "build-cost-map", scene_map / "cloud.ply", "-o", tmp_path / "m", "--resolution", "0.2"
    )
    assert r.exit_code == 0, r.output


def test_range_table_names_real_fields_and_covers_the_numbers():
    """RANGES stays in step with the config classes: no rule for a field that is gone, and
    every numeric field of the map, fusion, source and export configs has a rule."""
    import dataclasses

    import ipmap.config as config

    for cls_name, rules in config.RANGES.items():
        cls = getattr(config, cls_name)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        assert set(rules) <= set(fields), (cls_name, set(rules) - set(fields))
        numeric = {
            n for n, f in fields.items() if f.type in ("float", "int", "float | None", "int | None")
        }
        assert numeric <= set(rules), (cls_name, numeric - set(rules))
