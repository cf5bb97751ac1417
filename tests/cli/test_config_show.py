"""`ipmap config show`, the shipped example configs, and export-dataset's --config and goal
options."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from ipmap.config import ExportConfig, apply_overrides
from tests.support import ROOT, assert_clean_error, run_cli


def _show(which: str) -> str:
    r = run_cli("config", "show", which)
    assert r.exit_code == 0, r.output
    return r.output


def _map_config(path: Path, **options):
    from cli.build_cost_map import map_config_from

    return map_config_from(path, dict(options))


def test_map_config_show_reproduces_the_defaults(tmp_path):
    from ipmap.maps.build import MapConfig
    from ipmap.pipeline import default_fusion_config

    text = _show("map")
    assert "# Robot radius r" in text  # field docstrings become comments
    f = tmp_path / "map.yaml"
    f.write_text(text)
    cfg, fus = _map_config(f)
    assert cfg == MapConfig()
    assert fus == default_fusion_config(MapConfig())


def test_map_config_show_leaves_the_voxel_to_follow_the_resolution(tmp_path):
    # the fusion voxel is written as a comment, so a file with another resolution still fuses
    # at that resolution, as build-cost-map does without a file
    f = tmp_path / "map.yaml"
    f.write_text(_show("map").replace("resolution_m: 0.05", "resolution_m: 0.1"))
    cfg, fus = _map_config(f)
    assert cfg.cost.resolution_m == 0.1 and fus.voxel_size_m == 0.1


def test_export_config_show_reproduces_the_defaults(tmp_path):
    from cli.config import config_from_file

    f = tmp_path / "export.yaml"
    f.write_text(_show("export"))
    assert config_from_file(ExportConfig, f, {}) == ExportConfig()


def test_train_config_show_reproduces_the_defaults():
    from ipmap.train.config import TrainConfig

    data = yaml.safe_load(_show("train"))
    assert apply_overrides(TrainConfig(), data, "train") == TrainConfig()


def test_config_show_without_argument_prints_all_three():
    r = run_cli("config", "show")
    assert r.exit_code == 0, r.output
    docs = list(yaml.safe_load_all(r.output))
    assert len(docs) == 3
    assert "terrain" in docs[0] and "goals_per_frame" in docs[1] and "epochs" in docs[2]


def test_every_documented_field_gets_its_comment():
    from cli.config import field_docs
    from ipmap.maps.build import MapConfig
    from ipmap.train.config import TrainConfig

    for cls in (ExportConfig, MapConfig, TrainConfig):
        docs = field_docs(cls)
        missing = [
            f.name
            for f in dataclasses.fields(cls)
            if f.name not in docs and f.name not in ("terrain", "cost")
        ]
        assert not missing, (cls.__name__, missing)


def test_example_map_config_is_accepted():
    cfg, fus = _map_config(ROOT / "examples" / "map.yaml", robot_height_m=0.9)
    assert cfg.cost.resolution_m == 0.1 and cfg.cost.robot_radius_m == 0.4
    assert cfg.terrain.obstacle_height_m == 0.15
    assert cfg.terrain.robot_height_m == 0.9  # the command line wins
    assert fus.voxel_size_m == 0.1 and fus.max_depth_m == 8.0


def test_example_map_config_builds_a_map(demo_scene, tmp_path):
    from ipmap.maps.costmap import CostMap

    out = tmp_path / "map"
    r = run_cli(
        "build-cost-map",
        demo_scene,
        "-o",
        out,
        "--config",
        ROOT / "examples" / "map.yaml",
        "--robot-height",
        "0.9",
    )
    assert r.exit_code == 0, r.output
    cm = CostMap.load(out)
    assert cm.grid.resolution_m == pytest.approx(0.1)
    assert cm.setting("cost", "robot_radius_m") == 0.4
    assert cm.setting("terrain", "robot_height_m") == 0.9


def test_example_export_config_is_accepted():
    from cli.config import config_from_file

    cfg = config_from_file(ExportConfig, ROOT / "examples" / "export.yaml", {})
    assert cfg.goals == "costmap" and cfg.goal_distance_m == (2.0, 8.0)
    assert cfg.image_size == (96, 160)
    cfg.validate()


@pytest.fixture
def captured_export(monkeypatch):
    """export-dataset's ExportConfig, without exporting anything."""
    import ipmap.dataset

    seen = {}

    def fake_export(source, map_dir, output, src_cfg, cfg, progress_factory=None):
        seen["cfg"] = cfg
        return {"environment": "x"}

    monkeypatch.setattr(ipmap.dataset, "export_dataset", fake_export)
    return seen


def test_export_goal_options_reach_the_export_config(captured_export, tmp_path):
    r = run_cli(
        "export-dataset",
        tmp_path,
        "--map",
        tmp_path,
        "-o",
        tmp_path / "d",
        "--goals",
        "costmap",
        "--goals-per-frame",
        "3",
        "--goal-distance",
        "2,6",
        "--goal-max-bearing",
        "30",
    )
    assert r.exit_code == 0, r.output
    cfg = captured_export["cfg"]
    assert cfg.goals_per_frame == 3 and cfg.goal_distance_m == (2.0, 6.0)
    assert cfg.goal_max_bearing_deg == 30.0


def test_export_options_override_the_config_file(captured_export, tmp_path):
    f = tmp_path / "export.yaml"
    f.write_text("goals: costmap\ngoals_per_frame: 7\nseed: 4\nguard_frames: 3\n")
    r = run_cli(
        "export-dataset",
        tmp_path,
        "--map",
        tmp_path,
        "-o",
        tmp_path / "d",
        "--config",
        f,
        "--seed",
        "9",
    )
    assert r.exit_code == 0, r.output
    cfg = captured_export["cfg"]
    # the file's values, except where an option was given; untouched options keep the file's
    assert (cfg.goals, cfg.goals_per_frame, cfg.guard_frames, cfg.seed) == ("costmap", 7, 3, 9)
    assert cfg.compression == ExportConfig().compression


def test_export_config_file_errors_are_one_line(tmp_path):
    f = tmp_path / "export.yaml"
    f.write_text("goals_per_frme: 7\n")
    r = run_cli("export-dataset", tmp_path, "--map", tmp_path, "-o", tmp_path / "d", "--config", f)
    assert_clean_error(r, "export.yaml", "goals_per_frme")
    r = run_cli(
        "export-dataset", tmp_path, "--map", tmp_path, "-o", tmp_path / "d", "--goal-distance", "2"
    )
    assert r.exit_code != 0 and "--goal-distance" in r.output


def test_export_goal_options_change_the_dataset(demo_scene, tmp_path):
    out = tmp_path / "map"
    assert run_cli("build-cost-map", demo_scene, "-o", out).exit_code == 0
    r = run_cli(
        "export-dataset",
        demo_scene,
        "--map",
        out,
        "-o",
        tmp_path / "d",
        "--goals",
        "costmap",
        "--goals-per-frame",
        "2",
        "--goal-distance",
        "2,4",
        "--goal-max-bearing",
        "20",
        "--image-size",
        "36x64",
    )
    assert r.exit_code == 0, r.output
    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    export = manifest["environments"][0]["config"]["export"]
    assert export["goals_per_frame"] == 2 and export["goal_distance_m"] == [2.0, 4.0]
    assert export["goal_max_bearing_deg"] == 20.0
    from ipmap.dataset import DatasetReader

    r = DatasetReader(tmp_path / "d", split=None)
    g = r.envs[0].goal_start
    dist = np.linalg.norm(g[:, :2], axis=1)
    bearing = np.degrees(np.arctan2(g[:, 1], g[:, 0]))
    assert len(g) > 0 and dist.min() >= 2.0 - 1e-6 and dist.max() <= 4.0 + 1e-6
    assert abs(bearing).max() <= 20.0 + 1e-6
