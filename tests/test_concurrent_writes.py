"""The concurrent paths of build-cost-map and fusion write what the sequential ones wrote,
and leave nothing behind when a step fails."""

from __future__ import annotations

import numpy as np
import pytest

from ipmap.errors import DataError, InputError


def _leftovers(parent):
    return sorted(p.name for p in parent.iterdir()) if parent.exists() else []


def test_training_folder_left_by_a_failing_frame_writer_is_removed(
    demo_scene, tmp_path, monkeypatch
):
    """An error in the background frame writer fails the folder: no folder, no temporary
    sibling, no parent folder it created."""
    import ipmap.formats.iplanner_text as io
    from ipmap.config import SourceConfig
    from ipmap.maps.costmap import CostMap, Grid2D
    from ipmap.sources import open_source

    def broken(*args, **kwargs):
        raise InputError("depth/0.png: cannot copy (disk full)")

    monkeypatch.setattr(io, "write_frames", broken)
    seq = open_source(demo_scene, SourceConfig(max_frames=4))
    g = Grid2D(np.zeros(2), 0.1, (3, 4))
    cm = CostMap(
        g, {"cost": np.ones(g.shape, np.float32), "ground_height": np.zeros(g.shape, np.float32)}
    )
    out = tmp_path / "new" / "env"
    with pytest.raises(InputError, match="disk full"), io.TrainingFolderWriter(out, seq) as w:
        w.write_maps(cm, np.zeros((3, 3)), np.zeros((2, 3)))
    assert not out.parent.exists()
    assert _leftovers(tmp_path) == []


def test_training_folder_left_before_its_maps_is_not_renamed(demo_scene, tmp_path):
    from ipmap.config import SourceConfig
    from ipmap.formats.iplanner_text import TrainingFolderWriter
    from ipmap.sources import open_source

    seq = open_source(demo_scene, SourceConfig(max_frames=4))
    with (
        pytest.raises(RuntimeError, match="before its map files"),
        TrainingFolderWriter(tmp_path / "env", seq),
    ):
        pass
    assert _leftovers(tmp_path) == []


def test_a_failing_map_stage_leaves_neither_map_nor_training_folder(
    demo_scene, tmp_path, monkeypatch
):
    """The TrainingData frames are written while the map is built; when the map fails,
    they go too, and so does the cloud written meanwhile."""
    import ipmap.pipeline
    from ipmap.config import SourceConfig
    from ipmap.pipeline import build_map

    def fail(*args, **kwargs):
        raise DataError("no obstacle points (test)")

    monkeypatch.setattr(ipmap.pipeline, "build_cost_map", fail)
    with pytest.raises(DataError, match="no obstacle points"):
        build_map(
            demo_scene,
            tmp_path / "map",
            SourceConfig(max_frames=6),
            iplanner_out=tmp_path / "td" / "env",
        )
    assert _leftovers(tmp_path) == []


def test_job_outputs_equal_the_sequential_writers(demo_scene, tmp_path):
    """build_map's concurrent writes (cloud and sidecar, frames, map.h5, text maps) give the
    files the sequential steps give."""
    import json

    from ipmap.config import SourceConfig, to_dict
    from ipmap.formats.iplanner_text import write_training_folder
    from ipmap.inspect.render import render_panel, write_png
    from ipmap.maps.build import MapConfig, build_cost_map
    from ipmap.maps.cost_models import CostConfig
    from ipmap.maps.costmap import CostMap
    from ipmap.maps.terrain import TerrainConfig
    from ipmap.pipeline import build_map, default_fusion_config, fuse_source

    src = SourceConfig(max_frames=10)
    cfg = MapConfig(terrain=TerrainConfig(mode="absolute"), cost=CostConfig(model="iplanner"))
    build_map(demo_scene, tmp_path / "map", src, map_cfg=cfg, iplanner_out=tmp_path / "td")
    # the same steps, one after the other
    fus = default_fusion_config(cfg)
    ref = tmp_path / "ref"
    result, seq = fuse_source(demo_scene, ref / "cloud.ply", src, fus)
    pts = result.points
    cm, _ = build_cost_map(
        pts,
        cfg,
        base_heights=seq.T_world_base[:, 2, 3],
        trajectory_xyz=seq.T_world_cam[:, :3, 3],
        metadata={
            "source": seq.describe(),
            "source_config": to_dict(src),
            "fusion_config": to_dict(fus),
        },
    )
    cm.save(ref / "map.h5")
    write_png(ref / "preview.png", render_panel(cm, trajectory=seq.T_world_cam[:, :3, 3]))
    occ = pts[np.isin(cm.lookup("occupancy", pts[:, :2], outside=-1), (0, 1))]
    write_training_folder(
        ref / "td",
        seq,
        cm,
        pts,
        occ,
        "tsdf1",
        cfg.cost.clear_distance_m,
        cloud_file=ref / "cloud.ply",
    )
    for name in ("cloud.ply", "map.h5", "preview.png"):
        assert (tmp_path / "map" / name).read_bytes() == (ref / name).read_bytes(), name
    mine = sorted(p.relative_to(tmp_path / "td") for p in (tmp_path / "td").rglob("*"))
    assert mine == sorted(p.relative_to(ref / "td") for p in (ref / "td").rglob("*"))
    for rel in mine:
        if (ref / "td" / rel).is_file():
            assert (tmp_path / "td" / rel).read_bytes() == (ref / "td" / rel).read_bytes(), rel
    side = json.loads((tmp_path / "map" / "cloud.ply.json").read_text())
    want = json.loads((ref / "cloud.ply.json").read_text())
    for meta in (side, want):
        meta["summary"].pop("seconds")
    assert {k: side[k] for k in want} == want
    assert {"fingerprint", "cloud_bytes", "cloud_sha256"} <= set(side)
    assert CostMap.load(tmp_path / "map").layer("cost").shape == cm.layer("cost").shape


def test_lookup_matches_the_per_point_reference():
    from ipmap.maps.costmap import CostMap, Grid2D

    g = Grid2D(np.array([-0.3, 0.2]), 0.1, (7, 5))
    rng = np.random.default_rng(4)
    cm = CostMap(
        g,
        {
            "occupancy": rng.integers(-1, 2, g.shape).astype(np.int8),
            "cost": rng.random(g.shape).astype(np.float32),
        },
    )
    xy = rng.uniform(-0.8, 0.9, (500, 2))
    for name in cm.layers:
        arr = cm.layer(name)
        for outside in (np.nan, -1.0):
            want = []
            for p in xy:  # the plain definition: the cell containing the point, or outside
                i, j = np.rint((p - g.origin_xy) / g.resolution_m).astype(int)
                inside = 0 <= i < g.shape[0] and 0 <= j < g.shape[1]
                want.append(float(arr[i, j]) if inside else outside)
            got = cm.lookup(name, xy, outside)
            assert got.dtype == np.float64
            np.testing.assert_array_equal(got, np.array(want))
            np.testing.assert_array_equal(
                cm.lookup(name, xy.reshape(50, 10, 2), outside), np.array(want).reshape(50, 10)
            )
            assert cm.lookup(name, xy[7], outside).shape == ()


def test_fusion_does_not_depend_on_the_decode_threads(demo_scene):
    """Frames decoded ahead while the kernels load are added in frame order all the same."""
    import ipmap.fusion.voxels as F
    from ipmap.config import FusionConfig, SourceConfig
    from ipmap.sources import open_source

    seq = open_source(demo_scene, SourceConfig(max_frames=20))
    ref = F.fuse(seq, FusionConfig(), workers=1)
    for workers in (2, 3):
        res = F.fuse(seq, FusionConfig(), workers=workers)
        np.testing.assert_array_equal(res.points, ref.points)
        np.testing.assert_array_equal(res.counts, ref.counts)


@pytest.mark.parametrize("min_points", [1, 2, 3])
def test_centroids_match_numpy(min_points):
    """The compiled gather gives numpy's centroids, counts and voxel coordinates."""
    from ipmap.fusion.voxels import VoxelTable, unpack_keys

    rng = np.random.default_rng(min_points)
    pts = np.vstack([rng.uniform(-3, 3, (20_000, 3)), rng.normal(0, 0.05, (3000, 3))])
    table = VoxelTable(0.1)
    table.add_points(pts)
    keys, vals = table._k.compact(table.table, table.n_voxels)
    order = np.argsort(keys)
    sel = order[vals[:, 3].take(order) >= min_points]
    want = (
        vals[sel, :3] / vals[sel, 3][:, None],
        vals[sel, 3].astype(np.int64),
        unpack_keys(keys.take(sel)),
    )
    got = table.centroids(min_points)
    for a, b in zip(got, want, strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert len(got[0]) > 0


def test_commands_that_skip_the_teardown_still_write_and_report_everything(demo_scene, tmp_path):
    """``ipmap fuse`` and ``build-cost-map`` end without the interpreter's teardown: their
    output is still complete (flushed), their files whole, and errors still exit 2."""
    import json
    import os
    import subprocess
    import sys

    from ipmap.formats.ply import read_ply
    from tests.support import ROOT

    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def ipmap(*args):
        return subprocess.run(
            [sys.executable, "-m", "cli.main", *map(str, args)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )

    r = ipmap("fuse", demo_scene, "-o", tmp_path / "c.ply", "--max-frames", "5", "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert len(read_ply(tmp_path / "c.ply")) == summary["voxels"]
    r = ipmap("build-cost-map", demo_scene, "-o", tmp_path / "m", "--max-frames", "5", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["map"].endswith("map.h5")
    r = ipmap("fuse", demo_scene, "-o", tmp_path / "c.ply", "--max-frames", "5")
    assert r.returncode == 2 and r.stderr.startswith("error:") and "already exists" in r.stderr


def test_fast_exit_only_when_allowed_and_nothing_else_runs(monkeypatch):
    import threading

    from cli import fast_exit

    exits = []
    monkeypatch.setattr(fast_exit.os, "_exit", exits.append)
    monkeypatch.setattr(fast_exit, "_allowed", False)

    def done(code):
        def entry():
            raise SystemExit(code)

        return entry

    with pytest.raises(SystemExit):
        fast_exit.run(done(0))  # not allowed: the usual exit
    assert exits == []
    monkeypatch.setattr(fast_exit, "_allowed", True)
    with pytest.raises(SystemExit):  # (os._exit returns here: it is the test's stand-in)
        fast_exit.run(done(3))
    assert exits == [3]
    with pytest.raises(SystemExit):
        fast_exit.run(done("a message"))  # printed by the interpreter
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait)
    worker.start()
    try:
        with pytest.raises(SystemExit):
            fast_exit.run(done(0))  # a thread still running would be cut off
    finally:
        stop.set()
        worker.join()
    assert exits == [3]
