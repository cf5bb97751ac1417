"""Values a user can type that used to crash deep inside the work or lose data."""

from __future__ import annotations

import sys

import pytest

from tests.support import assert_clean_error, run_cli

HUGE = str(10**23)


def test_demo_refuses_a_folder_it_did_not_write_and_replaces_its_own_scene(tmp_path):
    user = tmp_path / "user"
    (user / "scene").mkdir(parents=True)
    (user / "scene" / "notes.txt").write_text("mine")
    r = run_cli("demo", "-o", user, "--frames", "12")
    assert r.exit_code != 0 and "scene/notes.txt" in r.output, r.output
    assert (user / "scene" / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in (user / "scene").iterdir()) == ["notes.txt"]
    demo = tmp_path / "demo"
    assert run_cli("demo", "-o", demo, "--frames", "14").exit_code == 0
    assert run_cli("demo", "-o", demo, "--frames", "12").exit_code == 0
    # the longer first run's frames are gone with it, not left beside the new poses
    assert len(list((demo / "scene" / "depth").iterdir())) == 12
    r = run_cli("demo", "-o", tmp_path / "d2", "--frames", "-5")
    assert r.exit_code == 2 and "--frames" in r.output


@pytest.mark.parametrize("text", ["1,,2,3,4", "1,2,3,4,", ",1,2,3,4"])
def test_an_empty_value_in_a_list_is_refused(demo_scene, tmp_path, text):
    r = run_cli("fuse", demo_scene, "-o", tmp_path / "c.ply", "--intrinsics", text)
    assert r.exit_code == 2 and "--intrinsics" in r.output, r.output


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["--shard-frames", HUGE], "--shard-frames"),
        (["--seed", HUGE], "--seed"),
        (["--lookahead-frames", HUGE], "--lookahead-frames"),
    ],
)
def test_huge_counts_are_refused_before_any_work(scene_map, demo_scene, tmp_path, args, option):
    r = run_cli("export-dataset", demo_scene, "--map", scene_map, "-o", tmp_path / "ds", *args)
    assert_clean_error(r, option, "below 2^31")
    assert not (tmp_path / "ds").exists()


def test_train_sizes_are_bounded():
    from ipmap.config import TrainConfig
    from ipmap.errors import ConfigError

    for bad in (
        {"workers": 100_000},
        {"image_size": (16000, 16000)},
        {"encoder_width": 10**6},
        {"input": "bev", "bev_cell_m": 1e-4},
        {"batch_size": 10**23},
    ):
        with pytest.raises(ConfigError):
            TrainConfig(**bad).validate()


def test_robot_height_is_bounded(scene_map, tmp_path):
    r = run_cli(
        "build-cost-map", scene_map / "cloud.ply", "-o", tmp_path / "m", "--robot-height", "1e20"
    )
    assert_clean_error(r, "--robot-height", "at most 1000")


def test_fast_exit_with_the_standard_streams_closed(monkeypatch):
    from cli import fast_exit

    exits = []
    monkeypatch.setattr(fast_exit.os, "_exit", exits.append)
    monkeypatch.setattr(fast_exit, "_allowed", True)
    monkeypatch.setattr(sys, "stdout", None)

    def entry():
        raise SystemExit(0)

    with pytest.raises(SystemExit):  # (os._exit returns here: it is the test's stand-in)
        fast_exit.run(entry)
    assert exits == [0]


def test_a_config_file_setting_one_value_twice_is_refused(scene_map, tmp_path):
    cfg = tmp_path / "map.yaml"
    cfg.write_text("resolution: 0.1\ncost: {resolution_m: 0.2}\n")
    r = run_cli("build-cost-map", scene_map / "cloud.ply", "-o", tmp_path / "m", "--config", cfg)
    assert_clean_error(r, "'resolution' and 'cost: resolution_m' both set cost.resolution_m")
    assert not (tmp_path / "m").exists()
