"""The worked examples of docs/extending.md: a source kind, a cost model and an export format
registered from outside ipmap, run through the public API and the command line. Each test
also checks that without the registration the same call is refused, so broken registry
wiring (a hard-coded list somewhere) fails here."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from ipmap import __version__
from ipmap.config import CostConfig, ExportConfig, SourceConfig, to_dict
from ipmap.errors import ConfigError, InputError
from ipmap.frames import Sequence
from ipmap.geometry.camera import Camera
from ipmap.maps.cost_models import CostLayers, GridCostModel
from ipmap.maps.costmap import CostMap
from ipmap.registry import COST_MODELS, EXPORT_FORMATS, SOURCE_KINDS, one_folder
from ipmap.sources import open_source
from tests.support import assert_clean_error, run_cli


# -- a source kind: a folder of .npy depth frames ---------------------------------------------
class NpyDepthReader:
    """Reads frame ``i`` of an npy folder (a plain object: worker processes can be handed it)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def __call__(self, i: int) -> np.ndarray:
        return np.load(self.folder / "depth" / f"{i}.npy")


class NpyFolderSource:
    """``depth/<i>.npy`` (float32 metres, 0 = no return), ``poses.txt`` (the 4x4
    world-from-camera pose of each frame as 16 numbers a line) and ``intrinsics.txt``
    (fx fy cx cy)."""

    name = "npy-folder"
    description = "npy folders with depth/*.npy and poses.txt"
    own_fields: frozenset[str] = frozenset()

    def looks_like(self, path: Path) -> bool:
        return (path / "poses.txt").is_file() and any((path / "depth").glob("*.npy"))

    def open(self, paths: list[Path], cfg: SourceConfig) -> Sequence:
        folder = one_folder(paths, self.name)
        poses = np.loadtxt(folder / "poses.txt", ndmin=2).reshape(-1, 4, 4)
        fx, fy, cx, cy = np.loadtxt(folder / "intrinsics.txt")
        h, w = np.load(folder / "depth" / "0.npy").shape
        n = len(poses)
        return Sequence(
            kind=self.name,
            path=str(folder),
            camera=Camera(w, h, fx, fy, cx, cy, 1.0),
            timestamps_s=np.arange(n) / 10.0,
            T_world_cam=poses,
            read_depth=NpyDepthReader(folder),
            source_indices=np.arange(n),
        )


@pytest.fixture
def npy_source():
    SOURCE_KINDS.register(NpyFolderSource())
    yield
    SOURCE_KINDS.unregister("npy-folder")


@pytest.fixture
def npy_folder(demo_scene, tmp_path) -> Path:
    """Every fourth frame of the demo garage, written as an npy folder."""
    seq = open_source(demo_scene).subset(np.arange(0, 40, 4))
    folder = tmp_path / "npy"
    (folder / "depth").mkdir(parents=True)
    for i, frame in enumerate(seq.frames()):
        np.save(folder / "depth" / f"{i}.npy", np.nan_to_num(frame.depth_m(), nan=0.0))
    np.savetxt(folder / "poses.txt", seq.T_world_cam.reshape(-1, 16))
    c = seq.camera
    np.savetxt(folder / "intrinsics.txt", [[c.fx, c.fy, c.cx, c.cy]])
    return folder


def test_extra_source_through_the_api(npy_source, npy_folder, demo_scene):
    seq = open_source(npy_folder)  # detected: no source_type given
    ref = open_source(demo_scene).subset(np.arange(0, 40, 4))
    assert seq.kind == "npy-folder" and len(seq) == len(ref) == 10
    np.testing.assert_allclose(seq.T_world_cam, ref.T_world_cam, atol=1e-12)
    a, b = seq.frame(3).depth_m(), ref.frame(3).depth_m()
    assert np.array_equal(np.isnan(a), np.isnan(b))
    np.testing.assert_array_equal(a[~np.isnan(a)], b[~np.isnan(b)])
    assert len(open_source(npy_folder, SourceConfig(source_type="npy-folder", stride=2))) == 5
    import ipmap.sources

    assert ipmap.sources.KINDS[-1] == "npy-folder"
    with pytest.raises(ConfigError, match="only apply to ROS bags, and this is a npy-folder"):
        open_source(npy_folder, SourceConfig(depth_topic="/depth"))


def test_extra_source_unregistered_is_refused(npy_folder):
    with pytest.raises(InputError, match="not a known source"):
        open_source(npy_folder)
    with pytest.raises(
        ConfigError, match="source_type must be one of iplanner, tum, 7scenes, rosbag or null"
    ):
        SourceConfig(source_type="npy-folder").validate()
    r = run_cli("info", npy_folder, "--source-type", "npy-folder")
    assert r.exit_code == 2 and "'npy-folder' is not one of" in r.output


def test_extra_source_through_the_cli(npy_source, npy_folder):
    r = run_cli("info", npy_folder, "--source-type", "npy-folder", "--json")
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["kind"] == "npy-folder" and info["frames"] == 10
    assert "npy-folder" in run_cli("fuse", "--help").output
    assert_clean_error(
        run_cli("info", npy_folder, "--time-source", "log"),
        "--time-source log",
        "only apply to ROS bags",
    )


# -- a cost model: 1 within the robot radius of an obstacle, else 0 ---------------------------
class InsideRadiusCost(GridCostModel):
    name = "inside-radius"
    description = "1 closer to an obstacle than the robot radius, 0 elsewhere"
    collision_cost = 0.5

    def fusion_voxel_m(self, resolution_m: float) -> float:
        return 0.5 * resolution_m

    def cost(self, layers: CostLayers) -> np.ndarray:
        return (layers.esdf < layers.cfg.cost.robot_radius_m).astype(np.float32)


@pytest.fixture
def inside_radius():
    COST_MODELS.register(InsideRadiusCost())
    yield
    COST_MODELS.unregister("inside-radius")


def floor_and_box() -> np.ndarray:
    """A 6 m square floor (z = 0, 2 cm spacing) and a 0.4 m box, 0.5 m high, at x = 1."""
    g = np.arange(-3.0, 3.0, 0.02)
    fx, fy = np.meshgrid(g, g, indexing="ij")
    floor = np.column_stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)])
    b = np.arange(0.0, 0.4, 0.02)
    bx, by, bz = np.meshgrid(b + 0.8, b - 0.2, np.arange(0.02, 0.5, 0.02), indexing="ij")
    box = np.column_stack([bx.ravel(), by.ravel(), bz.ravel()])
    return np.concatenate([floor, box])


def test_extra_cost_model_through_the_api(inside_radius, tmp_path):
    from ipmap.dataset.goals import collision_cost
    from ipmap.maps.build import MapConfig, build_cost_map
    from ipmap.pipeline import default_fusion_config

    cfg = MapConfig(cost=CostConfig(model="inside-radius", resolution_m=0.1))
    cm, summary = build_cost_map(floor_and_box(), cfg)
    assert summary["cost_model"] == "inside-radius"
    cost, esdf = cm.layers["cost"], cm.layers["esdf"]
    np.testing.assert_array_equal(cost, (esdf < 0.3).astype(np.float32))
    assert 0 < cost.sum() < cost.size
    # the box's footprint is 0.4 m: cells near its centre are inside, far ones outside
    assert cm.sample("cost", np.array([[1.0, 0.0], [-2.0, -2.0]])).tolist() == [1.0, 0.0]
    cm.save(tmp_path / "map")
    assert collision_cost(CostMap.load(tmp_path / "map")) == 0.5
    assert default_fusion_config(cfg).voxel_size_m == 0.05


def test_extra_cost_model_through_the_cli(inside_radius, tmp_path):
    from ipmap.formats.ply import write_ply

    write_ply(tmp_path / "cloud.ply", floor_and_box())
    r = run_cli(
        "build-cost-map",
        tmp_path / "cloud.ply",
        "-o",
        tmp_path / "map",
        "--cost-model",
        "inside-radius",
        "--resolution",
        "0.1",
        "--json",
    )
    assert r.exit_code == 0, r.output
    cm = CostMap.load(tmp_path / "map")
    assert cm.setting("cost", "model") == "inside-radius"
    np.testing.assert_array_equal(cm.layers["cost"], (cm.layers["esdf"] < 0.3).astype(np.float32))


def test_extra_cost_model_unregistered_is_refused(tmp_path):
    from ipmap.maps.build import MapConfig, build_cost_map

    with pytest.raises(ConfigError, match="model must be one of esdf, iplanner, got"):
        build_cost_map(floor_and_box(), MapConfig(cost=CostConfig(model="inside-radius")))
    r = run_cli(
        "build-cost-map",
        tmp_path / "cloud.ply",
        "-o",
        tmp_path / "map",
        "--cost-model",
        "inside-radius",
    )
    assert r.exit_code == 2 and "'inside-radius' is not one of 'esdf', 'iplanner'" in r.output


# -- an export format: one .npz per environment -------------------------------------------------
class NpzExport:
    name = "npz"
    description = "one <env>.npz of poses, depth and the cost map per environment"

    def write(
        self,
        source,
        map_dir: Path,
        out_dir: Path,
        name: str,
        src_cfg: SourceConfig,
        cfg: ExportConfig,
        progress_factory=None,
        frame_hook=None,
    ) -> dict:
        seq = open_source(source, src_cfg)
        cm = CostMap.load(map_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        target = out_dir / f"{name}.npz"
        if target.exists() and not cfg.overwrite:
            raise InputError(f"{target}: exists (set overwrite to replace it)")
        tmp = out_dir / f".{name}.npz.tmp"
        with open(tmp, "wb") as f:  # written whole under a temporary name, then renamed
            np.savez(
                f,
                T_world_cam=seq.T_world_cam,
                cost=cm.layers["cost"],
                depth_m=np.stack([fr.depth_m() for fr in seq.frames()]),
                made_by=json.dumps(
                    {
                        "ipmap_version": __version__,
                        "export_config": to_dict(cfg),
                        "source_config": to_dict(src_cfg),
                    }
                ),
            )
        os.replace(tmp, target)
        return {
            "dataset": str(out_dir),
            "environment": name,
            "format": self.name,
            "frames": len(seq),
        }


@pytest.fixture
def npz_export():
    EXPORT_FORMATS.register(NpzExport())
    yield
    EXPORT_FORMATS.unregister("npz")


def test_extra_export_format_through_the_api(npz_export, demo_scene, scene_map, tmp_path):
    from ipmap.dataset import export_dataset

    cfg = ExportConfig(format="npz", env_name="garage")
    summary = export_dataset(demo_scene, scene_map, tmp_path / "out", None, cfg)
    assert summary == {
        "dataset": str(tmp_path / "out"),
        "environment": "garage",
        "format": "npz",
        "frames": 40,
    }
    data = np.load(tmp_path / "out" / "garage.npz")
    seq = open_source(demo_scene)
    np.testing.assert_array_equal(data["T_world_cam"], seq.T_world_cam)
    np.testing.assert_array_equal(data["cost"], CostMap.load(scene_map).layers["cost"])
    assert data["depth_m"].shape == (40, seq.camera.height, seq.camera.width)
    assert json.loads(str(data["made_by"]))["export_config"]["format"] == "npz"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["garage.npz"]


def test_extra_export_format_through_the_cli(npz_export, demo_scene, scene_map, tmp_path):
    r = run_cli(
        "export-dataset",
        demo_scene,
        "--map",
        scene_map,
        "-o",
        tmp_path / "out",
        "--format",
        "npz",
        "--max-frames",
        "5",
        "--json",
    )
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["frames"] == 5
    assert len(np.load(tmp_path / "out" / "garage.npz")["T_world_cam"]) == 5


def test_extra_export_format_unregistered_is_refused(demo_scene, scene_map, tmp_path):
    from ipmap.dataset import export_dataset

    with pytest.raises(ConfigError, match="format must be one of hdf5, iplanner, got 'npz'"):
        export_dataset(demo_scene, scene_map, tmp_path / "out", None, ExportConfig(format="npz"))
    r = run_cli(
        "export-dataset", demo_scene, "--map", scene_map, "-o", tmp_path / "out", "--format", "npz"
    )
    assert r.exit_code == 2 and "'npz' is not one of 'hdf5', 'iplanner'" in r.output
    assert not (tmp_path / "out").exists()


def test_the_guide_examples_run(npy_folder, scene_map, demo_scene, tmp_path):
    """docs/extending.md's code blocks, run as they are: they register what they define."""
    import re

    from tests.support import ROOT

    text = (ROOT / "docs" / "extending.md").read_text()
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, re.S) if ".register(" in b]
    assert len(blocks) == 3
    try:
        for block in blocks:
            exec(compile(block, "docs/extending.md", "exec"), {})  # noqa: S102
        assert open_source(npy_folder).kind == "npy-folder"
        assert COST_MODELS.get("inside-radius").collision_cost == 0.5
        from ipmap.dataset import export_dataset

        out = export_dataset(
            demo_scene, scene_map, tmp_path / "out", None, ExportConfig(format="npz", env_name="g")
        )
        assert out["frames"] == 40 and (tmp_path / "out" / "g.npz").is_file()
    finally:
        SOURCE_KINDS.unregister("npy-folder")
        COST_MODELS.unregister("inside-radius")
        EXPORT_FORMATS.unregister("npz")
