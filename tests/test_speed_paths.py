"""The fast paths keep the results of the slow ones: lazy imports, exact text maps, depth
frames and PLYs copied instead of re-encoded."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.support import ROOT, run_cli

HEAVY = ("open3d", "torch", "ray", "h5py", "numba", "scipy")


@pytest.mark.parametrize(
    "statement",
    ["import cli.main", "import ipmap", "import ipmap.fusion.voxels, ipmap.formats.iplanner_text"],
)
def test_start_up_imports_stay_light(statement):
    """``ipmap --help`` (cli.main) and ``import ipmap`` load none of the slow packages;
    fusion loads numba only when it fuses."""
    code = (
        f"import sys; {statement}; "
        f"print([m for m in {(*HEAVY, 'numpy', 'cv2')!r} if m in sys.modules])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    ).stdout
    loaded = json.loads(out.strip().replace("'", '"'))
    if statement.startswith("import ipmap.fusion.voxels"):
        loaded = [m for m in loaded if m == "numba"]  # numpy's friends are fine there
    assert loaded == []


def test_lazy_package_attributes():
    import ipmap

    assert ipmap.Camera.__module__ == "ipmap.geometry.camera"
    assert ipmap.Sequence.__name__ == "Sequence"
    with pytest.raises(AttributeError):
        ipmap.no_such_thing  # noqa: B018


def test_cli_backend_choices_match_the_backends():
    from cli.build import BACKENDS as cli_backends
    from ipmap.project.backends import BACKENDS

    assert tuple(cli_backends) == tuple(BACKENDS)


def _special_values() -> np.ndarray:
    rng = np.random.default_rng(7)
    bits = rng.integers(0, 2**63, 40_000, dtype=np.int64).view(np.float64)
    bits = bits[np.isfinite(bits)]
    bits[::2] *= -1
    return np.concatenate(
        [
            bits,  # every magnitude, including subnormals and values beyond 1e+-270
            rng.normal(size=20_000),
            np.round(rng.normal(size=5_000) * 100, 2),
            10.0 ** np.arange(-300, 300),
            2.0 ** np.arange(-1070, 1020, 7),
            [
                0.0,
                -0.0,
                1.0,
                0.1,
                1 / 3,
                np.nan,
                np.inf,
                -np.inf,
                5e-324,
                1.7976931348623157e308,
                9.999999999999999e22,
                1e16,
                1e17,
                99999999999999999.0,
                1278675322477191.75,
            ],
        ]
    )


@pytest.mark.parametrize("shape", ["column", "rows", "map"])
def test_text_maps_read_back_exactly(tmp_path, shape):
    """What iPlanner's loader (np.loadtxt) reads from ipmap's text maps is bit for bit what
    it reads from np.savetxt's, for values of every magnitude."""
    from ipmap.formats.iplanner_text import write_text_map

    vals = _special_values()
    if shape == "column":
        a = vals
    elif shape == "rows":
        a = vals[: len(vals) // 3 * 3].reshape(-1, 3)
    else:
        a = np.random.default_rng(1).normal(size=(65, 65))
        a[3:9, 5:40] = 0.0
    write_text_map(tmp_path / "ours.txt", a, chunk_rows=1000)
    np.savetxt(tmp_path / "theirs.txt", a)
    ours = np.loadtxt(tmp_path / "ours.txt")
    theirs = np.loadtxt(tmp_path / "theirs.txt")
    assert ours.shape == theirs.shape
    np.testing.assert_array_equal(ours.view(np.int64), theirs.view(np.int64))
    np.testing.assert_array_equal(ours.view(np.int64), np.asarray(a).view(np.int64))


@pytest.mark.parametrize("kind", ["ordinary", "extreme"])
def test_kept_rows_of_a_formatted_cloud_are_the_kept_values_text(tmp_path, kind):
    """The map cloud's rows are formatted before the map exists and written once it says
    which to keep: the same bytes as formatting the kept points."""
    from ipmap.formats.iplanner_text import _text_rows, _write_kept_rows, write_text_map

    rng = np.random.default_rng(4)
    pts = rng.normal(size=(5000, 3)) * 10
    if kind == "extreme":  # rows that need Python's repr (beyond 1e+-270)
        pts[::97, 1] = 1e-300
    rows = _text_rows(pts)
    masks = {
        "all": np.ones(len(pts), bool),
        "none": np.zeros(len(pts), bool),
        "alternate": np.arange(len(pts)) % 2 == 0,
        "runs": (np.arange(len(pts)) // 333) % 3 != 1,
        "random": rng.random(len(pts)) < 0.9,
        "ends": np.r_[False, np.ones(len(pts) - 2, bool), False],
    }
    if kind == "extreme":
        masks["no extreme row"] = pts[:, 1] != 1e-300
    for name, keep in masks.items():
        _write_kept_rows(tmp_path / "kept.txt", rows, keep)
        write_text_map(tmp_path / "direct.txt", pts[keep])
        if kind == "ordinary":
            assert (tmp_path / "kept.txt").read_bytes() == (tmp_path / "direct.txt").read_bytes()
        if not keep.any():
            assert (tmp_path / "kept.txt").read_bytes() == b""
            continue
        # what iPlanner reads: exactly the kept values (repr where a row block needs it)
        back = np.loadtxt(tmp_path / "kept.txt", ndmin=2).reshape(-1, 3)
        assert np.array_equal(back.view(np.int64), pts[keep].view(np.int64)), name
    with pytest.raises(ValueError, match="keep: 3 rows for 5000"):
        _write_kept_rows(tmp_path / "bad.txt", rows, np.ones(3, bool))
    assert not (tmp_path / "bad.txt").exists()


def test_text_map_compiled_path_covers_ordinary_values():
    """Ordinary values never fall back to Python's repr, and come out short."""
    from ipmap.formats import _text_kernels as K
    from ipmap.formats.iplanner_text import format_text_rows

    a = np.array([[0.1, 2.5, -3.0, 1e-5, 123456.789, 0.0]])
    buf = np.empty(a.size * K.MAX_VALUE_BYTES + 1, np.uint8)
    assert K.format_rows(a, buf) > 0
    assert format_text_rows(a) == b"1.0e-1 2.5 -3.0 1.0e-5 1.23456789e5 0.0\n"
    assert K.format_rows(np.array([[1.0, 1e-300]]), buf) == -1  # row 0 needs the fallback


def test_millimetre_pngs_are_copied_not_reencoded(demo_scene, tmp_path, monkeypatch):
    import filecmp

    from ipmap.formats.iplanner_text import write_frames
    from ipmap.sources import open_source

    seq = open_source(demo_scene).subset(np.arange(0, 12, 3))
    write_frames(tmp_path / "linked", seq)
    for i, j in enumerate(range(0, 12, 3)):
        assert filecmp.cmp(
            tmp_path / "linked" / "depth" / f"{i}.png",
            demo_scene / "depth" / f"{j}.png",
            shallow=False,
        )

    def no_links(*_):
        raise OSError("cross-device link")

    monkeypatch.setattr(os, "link", no_links)
    write_frames(tmp_path / "copied", seq)
    for i, j in enumerate(range(0, 12, 3)):
        copied = tmp_path / "copied" / "depth" / f"{i}.png"
        assert copied.stat().st_ino != (demo_scene / "depth" / f"{j}.png").stat().st_ino
        assert filecmp.cmp(copied, demo_scene / "depth" / f"{j}.png", shallow=False)


def test_other_depth_is_still_converted_to_millimetres(demo_scene, tmp_path):
    """A source in other units (here 0.5 mm per unit) is decoded and written as mm."""
    import dataclasses

    import cv2

    from ipmap.formats.iplanner_text import depth_as_millimetres, is_millimetre_png, write_frames
    from ipmap.geometry.camera import Camera
    from ipmap.sources import open_source

    seq = open_source(demo_scene).subset(np.arange(2))
    c = seq.camera
    half_mm = dataclasses.replace(
        seq, camera=Camera(c.width, c.height, c.fx, c.fy, c.cx, c.cy, depth_scale_m=0.0005)
    )
    write_frames(tmp_path / "out", half_mm)
    raw = seq.read_depth(1)
    got = cv2.imread(str(tmp_path / "out" / "depth" / "1.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(got, depth_as_millimetres(raw, half_mm.camera))
    assert np.abs(got - raw * 0.5).max() <= 0.5 + 1e-3
    assert is_millimetre_png(tmp_path / "out" / "depth" / "1.png", (c.width, c.height))
    cv2.imwrite(str(tmp_path / "eight.png"), (raw // 256).astype(np.uint8))
    assert not is_millimetre_png(tmp_path / "eight.png", (c.width, c.height))
    assert not is_millimetre_png(tmp_path / "out" / "depth" / "1.png", (c.width + 1, c.height))


@pytest.fixture(scope="module")
def iplanner_job(demo_scene, tmp_path_factory) -> Path:
    """The iPlanner-compatible build of 6 demo frames: ``map/`` and ``td/env/`` under the
    returned folder (the tests below only read them)."""
    root = tmp_path_factory.mktemp("iplanner_job")
    r = run_cli(
        "build-cost-map",
        demo_scene,
        "-o",
        root / "map",
        "--max-frames",
        "6",
        "--cost-model",
        "iplanner",
        "--terrain",
        "absolute",
        "--iplanner-out",
        root / "td" / "env",
    )
    assert r.exit_code == 0, r.output
    return root


def test_ply_is_binary_exact_and_reused_for_the_training_folder(iplanner_job, tmp_path):
    import open3d as o3d

    from ipmap.formats.ply import read_ply, write_ply

    pts = np.random.default_rng(0).normal(size=(500, 3))
    write_ply(tmp_path / "p.ply", pts)
    assert b"binary_little_endian" in (tmp_path / "p.ply").read_bytes()[:80]
    np.testing.assert_array_equal(
        np.asarray(o3d.io.read_point_cloud(str(tmp_path / "p.ply")).points), pts
    )
    np.testing.assert_array_equal(read_ply(tmp_path / "p.ply"), pts)

    first, second = iplanner_job / "map" / "cloud.ply", iplanner_job / "td" / "env" / "cloud.ply"
    assert first.read_bytes() == second.read_bytes()
    np.testing.assert_array_equal(read_ply(second), read_ply(first))


def test_downsampling_and_outliers_match_open3d():
    """ipmap's voxel downsampling and statistical outlier removal keep what Open3D's keep."""
    import open3d as o3d

    from ipmap.fusion.voxels import remove_outliers, voxel_down_sample

    rng = np.random.default_rng(3)
    pts = np.vstack(
        [rng.normal(size=(4000, 3)) * [2.0, 1.0, 0.3], rng.uniform(-30, 30, (40, 3))]
    )  # a blob and scattered outliers
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    ref = np.asarray(pcd.voxel_down_sample(0.1).points)
    ours = voxel_down_sample(pts, 0.1)
    assert ours.shape == ref.shape
    np.testing.assert_array_equal(ours[np.lexsort(ours.T)], ref[np.lexsort(ref.T)])  # bit for bit
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    mine = remove_outliers(pts, 20, 2.0)
    np.testing.assert_array_equal(mine, np.asarray(kept))
    assert len(mine) < len(pts) - 20


def test_training_folder_maps_hold_the_map_values(iplanner_job):
    """iPlanner's loader gets the cost map's own values from the TrainingData text maps."""
    from ipmap.maps.costmap import CostMap

    cm = CostMap.load(iplanner_job / "map")
    data = iplanner_job / "td" / "env" / "maps" / "data"
    for fname, layer in (("tsdf1_map.txt", "cost"), ("tsdf1_ground.txt", "ground_height")):
        want = np.asarray(cm.layer(layer), dtype=np.float64)
        np.testing.assert_array_equal(np.loadtxt(data / fname), want)
    cloud = np.loadtxt(iplanner_job / "td" / "env" / "maps" / "cloud" / "tsdf1_cloud.txt")
    assert cloud.ndim == 2 and cloud.shape[1] == 3 and len(cloud) > 100


def test_info_of_a_map_stays_light(demo_scene, tmp_path):
    """``ipmap info MAP`` reads the map file only: no sources, OpenCV, scipy or numba."""
    r = run_cli("build-cost-map", demo_scene, "-o", tmp_path / "map", "--max-frames", "3")
    assert r.exit_code == 0, r.output
    code = (
        "import sys; from ipmap.inspect.info import describe; "
        f"assert describe({str(tmp_path / 'map')!r})['kind']; "
        f"print([m for m in {(*HEAVY, 'cv2')!r} if m in sys.modules and m != 'h5py'])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    ).stdout
    assert json.loads(out.strip().replace("'", '"')) == []
