"""The build-cost-map command: outputs, iPlanner folder, config files, reuse, bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from ipmap.formats.iplanner_text import read_training_maps
from ipmap.formats.ply import write_ply
from ipmap.maps.costmap import CostMap, Grid2D
from ipmap.sources import open_source
from tests.support import assert_clean_error, run_cli


@pytest.fixture(scope="module")
def built(demo_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("map")
    r = run_cli(
        "build-cost-map",
        demo_scene,
        "-o",
        out / "m",
        "--iplanner-out",
        out / "ip",
        "--esdf-3d",
        "--json",
    )
    assert r.exit_code == 0, r.output
    return out, json.loads(r.output[r.output.index("{") :])


def test_outputs(built):
    out, summary = built
    m = out / "m"
    for name in ("map.h5", "cloud.ply", "preview.png", "cloud.ply.json"):
        assert (m / name).is_file(), name
    cm = CostMap.load(m)
    assert set(cm.layers) >= {"occupancy", "esdf", "ground_height", "cost"}
    assert cm.esdf3d is not None and cm.esdf3d.ndim == 3
    assert cm.metadata["source"]["kind"] == "iplanner"
    assert summary["cost_model"] == "esdf"
    img = cv2.imread(str(m / "preview.png"))
    assert img is not None and img.shape[0] > 500
    r = run_cli("render", m, "-o", out / "slices.png", "--layer", "esdf3d")
    assert r.exit_code == 0, r.output
    assert cv2.imread(str(out / "slices.png")) is not None


def test_iplanner_folder_round_trip(built, demo_scene):
    out, _ = built
    ip = out / "ip"
    cm = CostMap.load(out / "m")
    maps = read_training_maps(ip)
    np.testing.assert_allclose(maps["cost"], cm.layer("cost"), rtol=1e-7)
    np.testing.assert_allclose(maps["ground"], cm.layer("ground_height"), rtol=1e-7)
    assert maps["voxel_m"] == cm.grid.resolution_m
    np.testing.assert_allclose(maps["start_xy"], cm.grid.origin_xy)
    assert maps["cloud"].shape[1] == 3
    # the folder is itself a readable iPlanner source with the same poses and depth
    back = open_source(ip)
    src = open_source(demo_scene)
    np.testing.assert_allclose(back.T_world_cam, src.T_world_cam, atol=1e-12)
    np.testing.assert_array_equal(back.frame(7).depth, src.frame(7).depth)
    lines = (ip / "odom_ground_truth.txt").read_text().splitlines()
    assert lines[0].startswith("[") and lines[0].endswith("]")
    intr = (ip / "depth_intrinsic.txt").read_text()
    assert intr.endswith("]\n") and len(intr[1:-2].split(",")) == 16


def test_rebuild_reuses_cloud_and_config_file(built, demo_scene, tmp_path):
    out, _ = built
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("cost:\n  robot_radius_m: 0.5\n  model: iplanner\nterrain:\n  mode: absolute\n")
    r = run_cli(
        "build-cost-map",
        demo_scene,
        "-o",
        out / "m",
        "--config",
        cfg,
        "--cost-model",
        "esdf",
        "--json",
    )
    assert r.exit_code == 0, r.output
    s = json.loads(r.output[r.output.index("{") :])
    assert s["fusion"]["reused"] is True
    assert s["cost_model"] == "esdf"  # the option overrides the file
    assert s["terrain"] == "absolute"  # the file overrides the default
    meta = CostMap.load(out / "m").metadata["map_config"]
    assert meta["cost"]["robot_radius_m"] == 0.5


def test_iplanner_model_from_cli(demo_scene, tmp_path):
    r = run_cli(
        "build-cost-map",
        demo_scene,
        "-o",
        tmp_path / "m",
        "--cost-model",
        "iplanner",
        "--terrain",
        "absolute",
        "--json",
    )
    assert r.exit_code == 0, r.output
    cm = CostMap.load(tmp_path / "m")
    assert cm.grid.shape[0] % 10 == 0
    side = json.loads((tmp_path / "m" / "cloud.ply.json").read_text())
    assert side["fusion_config"]["voxel_size_m"] == pytest.approx(0.045)  # 0.9 x voxel


def test_from_ply_and_render(built, tmp_path):
    out, _ = built
    r = run_cli("build-cost-map", out / "m" / "cloud.ply", "-o", tmp_path / "m2")
    assert r.exit_code == 0, r.output
    for layer in ("cost", "esdf", "occupancy", "height", "all"):
        r = run_cli(
            "render",
            tmp_path / "m2",
            "-o",
            tmp_path / f"{layer}.png",
            "--layer",
            layer,
            "--trajectory",
        )
        assert r.exit_code == 0, r.output
        assert cv2.imread(str(tmp_path / f"{layer}.png")) is not None
    r = run_cli("info", tmp_path / "m2", "--json")
    assert json.loads(r.output)["kind"] == "ipmap cost map"


def test_render_is_north_up():
    from ipmap.inspect.render import LEFT_PX, TITLE_PX, render_layer

    layers = {"occupancy": np.zeros((100, 60), np.int8)}
    layers["occupancy"][90:, 50:] = 1  # obstacle in the north-east corner (+x, +y)
    cm = CostMap(Grid2D(np.zeros(2), 0.1, (100, 60)), layers)
    img = render_layer(cm, "occupancy", min_px=100)
    # the map part is 100 px wide and 60 px high (scale 1), below the title line and right
    # of the y ticks, legend to the right
    img = img[TITLE_PX : TITLE_PX + 60, LEFT_PX : LEFT_PX + 100]
    top_right = img[2:8, 92:98]
    bottom_left = img[52:58, 2:8]
    assert top_right.mean() < 60 and bottom_left.mean() > 200


@pytest.mark.parametrize("case", ["empty", "nan", "garbage", "missing"])
def test_bad_clouds(tmp_path, case):
    p = tmp_path / "c.ply"
    if case == "empty":
        p.write_text(
            "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
            "property float y\nproperty float z\nend_header\n"
        )
        want = "no points"
    elif case == "nan":
        write_ply(p, np.full((20, 3), np.nan))
        want = "no points"
    elif case == "garbage":
        p.write_bytes(b"\x00\x01 not a ply")
        want = "not a PLY file"
    else:
        want = "not found"
    r = run_cli("build-cost-map", p, "-o", tmp_path / "m")
    assert_clean_error(r, want)
    assert not (tmp_path / "m" / "map.h5").exists()


def test_absurd_grid_is_refused(built, tmp_path):
    out, _ = built
    r = run_cli(
        "build-cost-map", out / "m" / "cloud.ply", "-o", tmp_path / "m", "--resolution", "0.0005"
    )
    line = assert_clean_error(r, "GB", "coarser resolution")
    assert "cells" in line


def test_no_obstacles_is_a_clear_error(tmp_path):
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(0, 5, (5000, 2)), rng.normal(0, 0.005, 5000)]
    write_ply(tmp_path / "floor.ply", floor)
    r = run_cli("build-cost-map", tmp_path / "floor.ply", "-o", tmp_path / "m")
    assert_clean_error(r, "no obstacle points")


def test_bad_config_file(demo_scene, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("cost:\n  robot_radius: 0.5\n")
    r = run_cli("build-cost-map", demo_scene, "-o", tmp_path / "m", "--config", cfg)
    assert_clean_error(r, "c.yaml", "unknown option 'robot_radius'")
    cfg.write_text("cost: [1, 2\n")
    r = run_cli("build-cost-map", demo_scene, "-o", tmp_path / "m", "--config", cfg)
    assert_clean_error(r, "does not parse")
