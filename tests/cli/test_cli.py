from __future__ import annotations

import json

from tests.support import run_cli


def test_demo_runs_end_to_end(tmp_path):
    r = run_cli("demo", "-o", tmp_path / "d", "--frames", "12")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "d" / "cloud.ply").is_file()
    assert (tmp_path / "d" / "scene" / "depth" / "11.png").is_file()
    # A second run into its own folder replaces its own outputs (make demo twice works).
    r = run_cli("demo", "-o", tmp_path / "d", "--frames", "12")
    assert r.exit_code == 0, r.output


def test_info_json_for_source(demo_scene):
    r = run_cli("info", demo_scene, "--json")
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["kind"] == "iplanner" and info["frames"] == 40
    assert info["image_size"] == "640x360"
    assert 30 < info["trajectory_length_m"] < 40
    assert info["depth_range_m"][0] > 0.2


def test_version():
    r = run_cli("--version")
    assert "ipmap" in r.output
