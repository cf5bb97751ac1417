"""`ipmap validate` on iPlanner TrainingData folders: what iPlanner's trainer reads."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ipmap.dataset.validate_iplanner import validate_iplanner
from tests.support import run_cli


@pytest.fixture(scope="module")
def training_root(demo_scene, tmp_path_factory) -> Path:
    """A TrainingData root (training_list.txt + one environment) written by ipmap."""
    base = tmp_path_factory.mktemp("iplanner")
    r = run_cli("build-cost-map", demo_scene, "-o", base / "map")
    assert r.exit_code == 0, r.output
    r = run_cli(
        "export-dataset",
        demo_scene,
        "--map",
        base / "map",
        "-o",
        base / "TrainingData",
        "--format",
        "iplanner",
        "--env-name",
        "garage",
    )
    assert r.exit_code == 0, r.output
    return base / "TrainingData"


@pytest.fixture
def env(training_root, tmp_path) -> Path:
    """A fresh copy of the root; returns its environment folder."""
    root = tmp_path / "TrainingData"
    shutil.copytree(training_root, root)
    return root / "garage"


def _problems(path: Path) -> list[str]:
    return validate_iplanner(path)[0]


def test_ipmap_written_folders_validate(training_root):
    r = run_cli("validate", training_root)
    assert r.exit_code == 0, r.output
    assert "ok (iPlanner TrainingData folder)" in r.output
    problems, summary = validate_iplanner(training_root)
    assert problems == []
    g = summary["environments"]["garage"]
    assert g["frames"] == 40 and g["image_size"] == "640x360" and g["maps"] == ["tsdf1"]
    r = run_cli("validate", training_root / "garage")
    assert r.exit_code == 0 and "ok (iPlanner TrainingData environment)" in r.output


def test_a_missing_image_misaligns_images_and_poses(env):
    (env / "depth" / "7.png").unlink()
    problems = _problems(env.parent)
    assert any("7.png is missing" in p for p in problems), problems
    assert any("39 depth images but 40 poses" in p for p in problems), problems


def test_a_last_pose_line_without_newline(env):
    odom = env / "odom_ground_truth.txt"
    odom.write_text(odom.read_text().rstrip("\n"))
    problems = _problems(env)
    assert len(problems) == 1 and "odom_ground_truth.txt:40" in problems[0], problems
    assert "newline" in problems[0]


def test_pose_lines_without_brackets(env):
    odom = env / "odom_ground_truth.txt"
    lines = odom.read_text().splitlines(keepends=True)
    lines[3] = lines[3].replace("[", "").replace("]", "")
    odom.write_text("".join(lines))
    problems = _problems(env)
    assert any("odom_ground_truth.txt:4" in p for p in problems), problems


def test_a_non_unit_quaternion(env):
    odom = env / "odom_ground_truth.txt"
    lines = odom.read_text().splitlines(keepends=True)
    lines[5] = "[1.0, 2.0, 0.5, 0.0, 0.0, 0.5, 0.5]\n"
    odom.write_text("".join(lines))
    assert any("odom_ground_truth.txt:6: quaternion" in p for p in _problems(env))


def test_an_8_bit_depth_image(env):
    cv2.imwrite(str(env / "depth" / "0.png"), np.zeros((360, 640), np.uint8))
    assert any("0.png" in p and "uint16" in p for p in _problems(env))


def test_map_files(env):
    data = env / "maps" / "data"
    ground = np.loadtxt(data / "tsdf1_ground.txt")
    np.savetxt(data / "tsdf1_ground.txt", ground[:-1])
    (env / "maps" / "params" / "tsdf1_param.txt").unlink()
    problems = _problems(env)
    assert any("tsdf1_ground.txt: shape" in p for p in problems), problems
    assert any("tsdf1_param.txt: missing" in p for p in problems), problems


def test_training_list_names_a_missing_environment(env):
    (env.parent / "training_list.txt").write_text("garage\noffice\n")
    r = run_cli("validate", env.parent)
    assert r.exit_code == 1
    assert "lists 'office'" in r.output and "1 problem(s)" in r.output


def test_root_without_training_list(env):
    (env.parent / "training_list.txt").unlink()
    problems = _problems(env.parent)
    assert len(problems) == 1 and "training_list.txt: missing" in problems[0]
    assert "garage" in problems[0]


def test_a_collected_data_recording_is_named_as_such(demo_scene):
    r = run_cli("validate", demo_scene)
    assert r.exit_code == 1
    assert "CollectedData recording" in r.output and "--iplanner-out" in r.output
