"""Dataset export, reading, splits, validation and crash safety on the synthetic scene."""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pytest

from ipmap.cache import file_sha256
from ipmap.config import ExportConfig
from ipmap.dataset import DatasetReader, export_dataset, validate
from ipmap.dataset.split import TRAIN, VAL, sample_split, split_frames
from ipmap.errors import ConfigError, DataError, InputError
from ipmap.sources import open_source
from tests.support import assert_clean_error, run_cli

CFG = ExportConfig(segment_frames=5, shard_frames=16)


@pytest.fixture(scope="module")
def dataset(demo_scene, scene_map, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ds") / "ds"
    export_dataset(demo_scene, scene_map, out, cfg=CFG)
    return out


def test_round_trip_depth_poses_and_goals(demo_scene, dataset):
    seq = open_source(demo_scene)
    reader = DatasetReader(dataset, split=None)
    assert len(reader.envs) == 1 and reader.envs[0].frames == len(seq) == 40
    env = reader.envs[0]
    assert len(env.shards) == 3  # 16 + 16 + 8 frames
    for f in seq.frames():
        assert np.array_equal(reader.depth_mm(0, f.index), f.depth)
        assert np.array_equal(env.T_world_cam[f.index], f.T_world_cam)
        assert np.array_equal(env.T_world_base[f.index], f.T_world_base)
    # Goals: position of frame min(i + a, N - 1) in base frame i, computed independently.
    n_checked = 0
    for i in range(len(reader)):
        s = reader[i]
        T = np.linalg.inv(seq.T_world_base[s.frame])
        p = seq.T_world_base[s.goal_frame][:, 3]
        assert np.allclose(s.goal, (T @ p)[:3], atol=1e-5)
        assert s.goal_frame - s.frame in (1, 6, 11, 16, 21) or s.goal_frame == len(seq) - 1
        z = seq.frame(s.frame).depth_m()
        expect = np.where(np.isfinite(z) & (z <= 10.0), z, 0.0)
        if i % 25 == 0:
            assert np.allclose(s.depth_m, expect, atol=1e-6)
        n_checked += 1
    m = json.loads((dataset / "manifest.json").read_text())
    e = m["environments"][0]
    assert n_checked == e["samples"]["train"] + e["samples"]["val"]
    assert m["schema_version"] == 1 and m["ipmap_version"] and e["config"]["export"]["seed"] == 0


def test_split_is_by_segment_and_seeded(dataset):
    reader = DatasetReader(dataset, split=None)
    env = reader.envs[0]
    import h5py

    with h5py.File(env.env_file) as f:
        segment = f["frames/segment"][()]
        frame_split = f["frames/split"][()]
    # No segment on both sides, and no sample ties a train frame to a val frame.
    for seg in np.unique(segment):
        assert len(np.unique(frame_split[segment == seg])) == 1
    split = env.sample_split
    assert set(np.unique(split)) <= {TRAIN, VAL}
    assert np.all(frame_split[env.start_frame] == split)
    assert np.all(frame_split[env.goal_frame] == split)
    val_frames = np.flatnonzero(frame_split == VAL)
    train_starts = env.start_frame[split == TRAIN]
    gap = np.abs(train_starts[:, None] - val_frames[None, :]).min(axis=1)
    assert gap.min() > CFG.guard_frames
    assert len(DatasetReader(dataset, "train")) + len(DatasetReader(dataset, "val")) == len(split)
    a = split_frames(400, 0.1, "segment", 10, seed=0)[1]
    assert np.array_equal(a, split_frames(400, 0.1, "segment", 10, seed=0)[1])
    assert not np.array_equal(a, split_frames(400, 0.1, "segment", 10, seed=1)[1])
    assert (a == VAL).sum() == 40


def test_sample_split_drops_cross_pairs():
    frame_split = np.array([0] * 10 + [1] * 10, np.int8)
    s, dropped = sample_split(np.array([0, 8, 12]), np.array([5, 12, 19]), frame_split, 0)
    assert list(s) == [TRAIN, -1, VAL] and sum(dropped.values()) == 1
    s, _ = sample_split(np.array([0, 8, 12]), np.array([-1, -1, -1]), frame_split, 3)
    assert list(s) == [TRAIN, -1, VAL]


def _copy(dataset: Path, tmp_path: Path) -> Path:
    out = tmp_path / "ds"
    shutil.copytree(dataset, out)
    return out


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete", "manifest", "extra"])
def test_validate_names_the_damaged_shard(dataset, tmp_path, damage):
    ds = _copy(dataset, tmp_path)
    assert validate(ds)[0] == []
    shard = ds / "envs" / "garage" / "shard-00001.h5"
    if damage == "flip":
        data = bytearray(shard.read_bytes())
        data[len(data) // 2] ^= 0xFF
        shard.write_bytes(bytes(data))
    elif damage == "truncate":
        shard.write_bytes(shard.read_bytes()[:1000])
    elif damage == "delete":
        shard.unlink()
    elif damage == "manifest":
        m = json.loads((ds / "manifest.json").read_text())
        m["environments"][0]["shards"][1]["sha256"] = "0" * 64
        (ds / "manifest.json").write_text(json.dumps(m))
    else:
        shutil.copy(shard, shard.with_name("shard-00099.h5"))
    problems, _ = validate(ds)
    name = "shard-00099.h5" if damage == "extra" else "shard-00001.h5"
    assert problems and any(name in p for p in problems), problems
    r = run_cli("validate", ds)
    assert r.exit_code == 1 and name in r.output


def test_validate_catches_bad_indices_even_with_fresh_checksums(dataset, tmp_path):
    import h5py

    ds = _copy(dataset, tmp_path)
    env = ds / "envs" / "garage" / "env.h5"
    with h5py.File(env, "r+") as f:
        f["samples/goal_frame"][0] = 999
    m = json.loads((ds / "manifest.json").read_text())
    m["environments"][0]["env_sha256"] = file_sha256(env)
    (ds / "manifest.json").write_text(json.dumps(m))
    problems, _ = validate(ds)
    assert any("goal frames out of range" in p for p in problems), problems


def test_interrupted_export_leaves_nothing_and_rerun_succeeds(
    demo_scene, scene_map, dataset, tmp_path
):
    ds = _copy(dataset, tmp_path)
    before = (ds / "manifest.json").read_text()

    def boom(j: int) -> None:
        if j == 20:
            raise KeyboardInterrupt  # what Ctrl-C does in the middle of shard 1

    with pytest.raises(KeyboardInterrupt):
        export_dataset(
            demo_scene, scene_map, ds, cfg=replace(CFG, env_name="second"), frame_hook=boom
        )
    assert (ds / "manifest.json").read_text() == before
    assert sorted(p.name for p in (ds / "envs").iterdir()) == ["garage"]
    assert validate(ds)[0] == []
    # A hard kill leaves the temporary folder: not data, flagged, and cleaned by the next run.
    stale = ds / "envs" / ".second.tmp123"
    (stale).mkdir()
    (stale / "shard-00000.h5").write_bytes(b"partial")
    assert any(".second.tmp123" in p for p in validate(ds)[0])
    export_dataset(demo_scene, scene_map, ds, cfg=replace(CFG, env_name="second"))
    assert not stale.exists()
    assert validate(ds)[0] == []


def test_append_keeps_the_first_and_overwrite_replaces_one(
    demo_scene, scene_map, dataset, tmp_path
):
    ds = _copy(dataset, tmp_path)
    first = {p.name: file_sha256(p) for p in (ds / "envs" / "garage").iterdir()}
    export_dataset(
        demo_scene, scene_map, ds, cfg=replace(CFG, env_name="costmap_env", goals="costmap", seed=3)
    )
    assert {p.name: file_sha256(p) for p in (ds / "envs" / "garage").iterdir()} == first
    reader = DatasetReader(ds, split=None)
    assert [e.name for e in reader.envs] == ["garage", "costmap_env"]
    with pytest.raises(InputError, match="already exists"):
        export_dataset(demo_scene, scene_map, ds, cfg=replace(CFG, env_name="costmap_env"))
    export_dataset(
        demo_scene,
        scene_map,
        ds,
        cfg=replace(CFG, env_name="costmap_env", overwrite=True, compression="gzip"),
    )
    assert {p.name: file_sha256(p) for p in (ds / "envs" / "garage").iterdir()} == first
    m = json.loads((ds / "manifest.json").read_text())
    assert [e["name"] for e in m["environments"]] == ["garage", "costmap_env"]
    assert m["totals"]["frames"] == 80
    assert validate(ds)[0] == []


def test_costmap_goals_are_free_observed_and_reachable_distances(demo_scene, scene_map, tmp_path):
    from ipmap.maps.costmap import FREE, CostMap

    cfg = replace(CFG, goals="costmap", goals_per_frame=4, goal_distance_m=(1.0, 6.0))
    export_dataset(demo_scene, scene_map, tmp_path / "a", cfg=cfg)
    export_dataset(demo_scene, scene_map, tmp_path / "b", cfg=cfg)
    cm = CostMap.load(scene_map)
    env = DatasetReader(tmp_path / "a", split=None).envs[0]
    assert np.all(env.goal_frame == -1)
    g = env.goal_world
    assert np.all(cm.lookup("occupancy", g[:, :2]) == FREE)
    assert np.all(cm.sample("esdf", g[:, :2]) > 0.3)
    d = np.linalg.norm(env.goal_start[:, :2], axis=1)
    assert d.min() >= 1.0 - 1e-6 and d.max() <= 6.0 + 1e-6
    bearing = np.degrees(np.abs(np.arctan2(env.goal_start[:, 1], env.goal_start[:, 0])))
    assert bearing.max() <= 45.0 + 1e-6
    assert np.all(cm.sample("esdf", env.T_world_base[env.start_frame, :2, 3]) > 0.3)
    # Reaching the goal never forces a collision: its cost is below the threshold (1.0).
    assert np.all(cm.sample("cost", g[:, :2]) < 1.0)
    other = DatasetReader(tmp_path / "b", split=None).envs[0]
    assert np.array_equal(env.goal_world, other.goal_world)  # same seed, same goals
    # Reproducible to the byte: same input and config, same files and manifest.
    for name in ("env.h5", "shard-00000.h5", "shard-00002.h5"):
        assert file_sha256(tmp_path / "a" / "envs" / "garage" / name) == file_sha256(
            tmp_path / "b" / "envs" / "garage" / name
        )
    assert (tmp_path / "a" / "manifest.json").read_text() == (
        tmp_path / "b" / "manifest.json"
    ).read_text()


def _read_some(reader: DatasetReader, idx: list[int]) -> list[float]:
    return [float(reader[i].depth_m.sum() + reader[i].goal.sum()) for i in idx]


def test_reader_is_safe_in_worker_processes(dataset):
    reader = DatasetReader(dataset, split="train")
    idx = list(range(0, len(reader), 7))
    here = _read_some(reader, idx)  # opens handles in this process first
    with ProcessPoolExecutor(2, mp_context=get_context("fork")) as pool:
        parts = list(pool.map(_read_some, [reader, reader], [idx[::2], idx[1::2]]))
    assert parts[0] == here[::2] and parts[1] == here[1::2]


def test_image_size_resizes_depth_and_scales_intrinsics(demo_scene, scene_map, tmp_path):
    export_dataset(demo_scene, scene_map, tmp_path / "s", cfg=replace(CFG, image_size=(90, 160)))
    reader = DatasetReader(tmp_path / "s", split=None)
    cam = reader.envs[0].camera
    assert (cam.height, cam.width) == (90, 160)
    assert np.isclose(cam.fx, 205.4696 / 4)
    assert reader[0].depth_m.shape == (90, 160)


def test_iplanner_format_and_training_list(demo_scene, scene_map, tmp_path):
    from ipmap.formats.iplanner_text import read_training_maps

    out = tmp_path / "TrainingData"
    export_dataset(
        demo_scene, scene_map, out, cfg=replace(CFG, format="iplanner", env_name="garage")
    )
    export_dataset(
        demo_scene, scene_map, out, cfg=replace(CFG, format="iplanner", env_name="garage_b")
    )
    assert (out / "training_list.txt").read_text() == "garage\ngarage_b\n"
    maps = read_training_maps(out / "garage")
    assert maps["cost"].ndim == 2
    seq = open_source(out / "garage")
    assert len(seq) == 40


def test_cli_export_info_render_validate(demo_scene, scene_map, tmp_path):
    ds = tmp_path / "ds"
    r = run_cli(
        "export-dataset",
        demo_scene,
        "--map",
        scene_map,
        "-o",
        ds,
        "--segment-frames",
        "5",
        "--compression",
        "none",
        "--json",
    )
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    assert summary["frames"] == 40 and summary["samples_train"] > summary["samples_val"] > 0
    r = run_cli("info", ds)
    assert r.exit_code == 0 and "ipmap dataset" in r.output and "40 frames" in r.output
    r = run_cli("render", ds, "--env", "garage", "-o", tmp_path / "g.png")
    assert r.exit_code == 0, r.output
    import cv2

    assert cv2.imread(str(tmp_path / "g.png")) is not None
    r = run_cli("validate", ds)
    assert r.exit_code == 0 and "ok" in r.output
    r = run_cli("validate", scene_map)
    assert r.exit_code == 0, r.output


def test_cli_export_bad_input(demo_scene, scene_map, tmp_path):
    r = run_cli("export-dataset", demo_scene, "--map", tmp_path / "nomap", "-o", tmp_path / "d")
    assert_clean_error(r, "nomap")
    r = run_cli(
        "export-dataset",
        demo_scene,
        "--map",
        scene_map,
        "-o",
        tmp_path / "d",
        "--env-name",
        "bad name/",
    )
    assert_clean_error(r, "environment name")
    r = run_cli(
        "export-dataset",
        demo_scene,
        "--map",
        scene_map,
        "-o",
        tmp_path / "d",
        "--val-fraction",
        "1.5",
    )
    assert_clean_error(r, "--val-fraction must be a number in [0, 1), got 1.5")
    assert not (tmp_path / "d").exists()
    with pytest.raises(ConfigError):
        DatasetReader(tmp_path, split="test")


def test_map_of_another_scene_is_refused(scene_map, ramp_scene, tmp_path):
    import h5py

    from ipmap.maps.costmap import CostMap

    cm = CostMap.load(scene_map)
    cm.grid = replace(cm.grid, origin_xy=cm.grid.origin_xy + 500.0)
    far = tmp_path / "far"
    far.mkdir()
    cm.save(far / "map.h5")
    with pytest.raises(DataError, match="lie on the map"):
        export_dataset(ramp_scene, far, tmp_path / "d", cfg=CFG)
    assert h5py.is_hdf5(far / "map.h5")
