from __future__ import annotations

import numpy as np
import pytest

from ipmap.config import FusionConfig, SourceConfig
from ipmap.formats.ply import read_ply
from ipmap.fusion.voxels import FrameIntegrator, fuse, pack_keys, unpack_keys
from ipmap.pipeline import fuse_source
from ipmap.sim.synth import load_scene_spec
from ipmap.sources import open_source
from tests.support import assert_clean_error, run_cli, shared


def naive_voxels(seq, cfg):
    """Reference: every frame back-projected in float64, grouped with np.unique."""
    keys, pts = [], []
    for f in seq.frames(prefetch=0):
        z = f.depth_m().astype(np.float64)
        ok = (z >= cfg.min_depth_m) & (z <= cfg.max_depth_m)
        p = f.camera.backproject_organized(z)[ok].astype(np.float64)
        w = p @ f.T_world_cam[:3, :3].T + f.T_world_cam[:3, 3]
        keys.append(pack_keys(np.floor(w / cfg.voxel_size_m).astype(np.int64)))
        pts.append(w)
    k = np.concatenate(keys)
    w = np.concatenate(pts)
    uk, inv, counts = np.unique(k, return_inverse=True, return_counts=True)
    cent = np.stack([np.bincount(inv, weights=w[:, i]) for i in range(3)], 1) / counts[:, None]
    return uk, cent, counts


class FloatDepthReader:
    """A source's depth as float32 images with NaN holes, as 32FC1 images arrive: fusion
    sums those with weighted float sums instead of the integer prefix sums it uses for
    16-bit depth."""

    def __init__(self, seq):
        self.read = seq.read_depth

    def __call__(self, i):
        z = self.read(i).astype(np.float32)
        z[z == 0] = np.nan
        return z


@pytest.mark.parametrize("scene", ["3dmatch", "demo", "demo-float"])
def test_fusion_matches_naive_reference(scene, demo_scene):
    """Same voxels, counts and centroids as a float64 reference. The demo scene's wide
    field of view and 10 m range put points far out along oblique rays, where a too-narrow
    per-frame key field once wrapped around and merged distant voxels."""
    if scene == "3dmatch":
        seq = open_source(shared("3dmatch"))
    else:
        seq = open_source(demo_scene, SourceConfig(max_frames=12))
    if scene == "demo-float":
        import dataclasses

        seq = dataclasses.replace(seq, read_depth=FloatDepthReader(seq))
    cfg = FusionConfig(voxel_size_m=0.05)
    res = fuse(seq, cfg)
    uk, cent, counts = naive_voxels(seq, cfg)
    assert res.points_integrated == counts.sum()
    got = pack_keys(res.voxel_coords)
    assert len(np.unique(got)) == len(got)
    # Every centroid lies in its own voxel (up to float32 rounding at the faces).
    lo = res.voxel_coords * cfg.voxel_size_m
    assert np.all(res.points >= lo - 1e-4) and np.all(res.points <= lo + cfg.voxel_size_m + 1e-4)
    # A point exactly on a voxel face may land on either side in float32: allow a sliver.
    common = np.intersect1d(got, uk)
    assert len(common) >= 0.995 * len(uk)
    assert abs(len(res.points) - len(uk)) <= 0.005 * len(uk)
    order = np.argsort(uk)
    idx = np.searchsorted(uk[order], common)
    ref_c, ref_n = cent[order][idx], counts[order][idx]
    sel = np.isin(got, common)
    by_key = np.argsort(got[sel])
    mine, mine_n = res.points[sel][by_key], res.counts[sel][by_key]
    assert np.mean(mine_n == ref_n) > 0.995
    same = mine_n == ref_n
    assert np.abs(mine[same] - ref_c[same]).max() < 1e-4


def test_key_packing_round_trip():
    v = np.array([[0, 0, 0], [-5, 7, -1], [2**20 - 1, -(2**20), 12345]])
    np.testing.assert_array_equal(unpack_keys(pack_keys(v)), v)
    ks = pack_keys(v)
    assert np.array_equal(np.argsort(ks), np.lexsort((v[:, 2], v[:, 1], v[:, 0])))


def test_synthetic_points_lie_on_surfaces(demo_scene):
    res = fuse(open_source(demo_scene), FusionConfig(voxel_size_m=0.05))
    spec = load_scene_spec(demo_scene)
    d = spec.surface_distance(res.points)
    assert len(res.points) > 100_000
    assert d.max() <= 0.05  # within one voxel of a box, pillar or ground surface
    assert np.median(d) < 0.005


def test_invalid_depth_never_becomes_a_point(demo_scene):
    seq = open_source(demo_scene, SourceConfig(max_frames=3))
    cfg = FusionConfig(min_depth_m=1.0, max_depth_m=3.0)
    res = fuse(seq, cfg)
    n_valid = 0
    for f in seq.frames():
        z = f.depth_m()
        n_valid += int(((z >= 1.0) & (z <= 3.0)).sum())
    assert res.points_integrated == n_valid
    cams = seq.T_world_cam[:, :3, 3]
    dist = np.min(np.linalg.norm(res.points[:, None, :] - cams[None], axis=2), axis=1)
    assert dist.max() < 3.0 / np.cos(np.arctan(320 / 205.47)) + 0.1


def test_memory_is_bounded_by_the_map(demo_scene):
    """Integrating the same frames again leaves the voxel table the same size."""
    seq = open_source(demo_scene, SourceConfig(max_frames=10))
    integ = FrameIntegrator(seq.camera, FusionConfig())
    table = integ.new_table()
    sizes = []
    for _ in range(3):
        for f in seq.frames():
            integ.integrate(table, f.depth, f.T_world_cam)
        sizes.append((table.n_voxels, table.nbytes()))
    assert sizes[0] == sizes[1] == sizes[2]


def test_voxel_table_grows_and_matches_unique():
    """Points added in many small batches through several rehashes: the same voxels,
    counts and sums as np.unique over all of them."""
    from ipmap.fusion.voxels import VoxelTable

    rng = np.random.default_rng(0)
    pts = rng.uniform(-3.0, 3.0, (60_000, 3))
    pts[::3] = pts[1::3][: len(pts[::3])]  # many voxels hit more than once
    table = VoxelTable(0.05, reserve=500)
    start_slots = table.slots
    for batch in np.array_split(pts, 40):
        table.add_points(batch)
    assert table.slots > 4 * start_slots  # it did grow
    got, counts, vox = table.centroids()
    keys = pack_keys(np.floor(pts / 0.05).astype(np.int64))
    uk, inv, ref_counts = np.unique(keys, return_inverse=True, return_counts=True)
    np.testing.assert_array_equal(pack_keys(vox), uk)
    np.testing.assert_array_equal(counts, ref_counts)
    ref = np.stack([np.bincount(inv, weights=pts[:, i]) for i in range(3)], 1) / ref_counts[:, None]
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def test_multiview_consistency_on_real_data():
    """Points fused from frame 0 land on the surface that frames 1 and 2 see."""
    seq = open_source(shared("3dmatch"))
    one = seq.subset(np.array([0]))
    res = fuse(one, FusionConfig(voxel_size_m=0.01, max_depth_m=6.0))
    cam = seq.camera
    for j in (1, 2):
        f = seq.frame(j)
        T = np.linalg.inv(f.T_world_cam)
        pc = res.points @ T[:3, :3].T + T[:3, 3]
        front = pc[:, 2] > 0.3
        pc = pc[front]
        u = np.round(pc[:, 0] / pc[:, 2] * cam.fx + cam.cx).astype(int)
        v = np.round(pc[:, 1] / pc[:, 2] * cam.fy + cam.cy).astype(int)
        inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        z = f.depth_m()[v[inside], u[inside]]
        ok = np.isfinite(z)
        err = np.abs(z[ok] - pc[inside][ok, 2])
        assert ok.sum() > 50_000
        assert np.median(err) < 0.03, (j, np.median(err))
    # and a far-apart viewpoint does not agree by accident (the test can fail)
    f = seq.frame(4)
    T = np.linalg.inv(f.T_world_cam) @ seq.T_world_cam[0]
    assert np.linalg.norm(T[:3, 3]) > 0.2


def test_fuse_cli_writes_ply_and_sidecar(demo_scene, tmp_path):
    out = tmp_path / "cloud.ply"
    r = run_cli("fuse", demo_scene, "-o", out, "--max-frames", "5", "--voxel-size", "0.1")
    assert r.exit_code == 0, r.output
    assert "frames used: 5" in r.output
    pts = read_ply(out)
    assert len(pts) > 1000
    import json

    meta = json.loads((tmp_path / "cloud.ply.json").read_text())
    assert meta["fusion_config"]["voxel_size_m"] == 0.1
    assert meta["ipmap_version"]
    # An existing cloud is replaced only when asked.
    before = out.read_bytes()
    again = ("fuse", demo_scene, "-o", out, "--max-frames", "2", "--voxel-size", "0.1")
    assert_clean_error(run_cli(*again), str(out), "--overwrite")
    assert out.read_bytes() == before
    assert run_cli(*again, "--overwrite").exit_code == 0
    assert out.read_bytes() != before


def test_tsdf_mode_surface(demo_scene, tmp_path):
    res, _ = fuse_source(
        demo_scene,
        tmp_path / "t.ply",
        SourceConfig(max_frames=8),
        FusionConfig(voxel_size_m=0.05, tsdf=True),
    )
    d = load_scene_spec(demo_scene).surface_distance(res.points)
    assert len(res.points) > 10_000
    assert np.percentile(d, 99) < 0.05


def test_fusion_is_deterministic(demo_scene):
    """Bit-identical for any number of workers."""
    seq = open_source(demo_scene, SourceConfig(max_frames=35))
    a = fuse(seq, workers=3)
    b = fuse(seq, workers=1)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.counts, b.counts)
    assert a.frames_used == b.frames_used == len(seq)


def test_fusion_is_the_same_for_any_worker_count_and_room(demo_scene):
    """Frames are decoded by whichever thread is free and added in frame order: the table,
    so the cloud, is bit for bit the same for 1-5 workers and any number in flight."""
    from ipmap.fusion import voxels

    seq = open_source(demo_scene, SourceConfig(max_frames=30))
    ref = fuse(seq, workers=1)
    for workers in (2, 3, 5):
        got = fuse(seq, workers=workers)
        np.testing.assert_array_equal(got.points, ref.points)
        np.testing.assert_array_equal(got.counts, ref.counts)
        assert got.frames_used == ref.frames_used == 30
    for in_flight in (1, 2):
        adds = voxels._OrderedAdds(
            voxels.FrameIntegrator(seq.camera, FusionConfig()), None, in_flight
        )
        integ = adds.integ
        adds.run(lambda i, k=integ: k.runs(seq.read_depth(i), seq.T_world_cam[i]), len(seq), 3)
        assert adds.used == 30 and adds.table.points_added == ref.points_integrated


@pytest.mark.parametrize("workers", [1, 2, 4])
def test_the_first_bad_frame_is_reported_and_nothing_hangs(demo_scene, tmp_path, workers):
    """Two unreadable frames: the earlier one is named whatever the threads did, and the
    threads waiting for room are let go."""
    import shutil

    d = tmp_path / "env"
    shutil.copytree(demo_scene, d)
    for k in (7, 19):
        (d / "depth" / f"{k}.png").write_bytes(b"\x89PNG not really")
    seq = open_source(d)
    with pytest.raises(Exception, match="7.png: not a readable image"):
        fuse(seq, workers=workers)


def test_fusion_with_jumping_cameras_matches_reference(demo_scene):
    """Frames far apart are never reduced with one local origin (their keys would wrap)."""
    import dataclasses

    seq = open_source(demo_scene, SourceConfig(max_frames=8))
    T = seq.T_world_cam.copy()
    T[1::2, 1, 3] -= 40.0  # every other camera 40 m away: far beyond any group's budget
    T[1::2, 2, 3] += 40.0
    seq = dataclasses.replace(seq, T_world_cam=T)
    cfg = FusionConfig(voxel_size_m=0.05)
    res = fuse(seq, cfg)
    uk, _, counts = naive_voxels(seq, cfg)
    got = pack_keys(res.voxel_coords)
    assert abs(len(got) - len(uk)) <= 0.005 * len(uk)
    assert len(np.intersect1d(got, uk)) >= 0.995 * len(uk)
    assert res.points_integrated == counts.sum()


def test_folder_readers_pickle(demo_scene):
    """Folder sources read depth through a plain object, not a closure."""
    import pickle

    seq = open_source(demo_scene)
    reader = pickle.loads(pickle.dumps(seq.read_depth))
    np.testing.assert_array_equal(reader(3), seq.read_depth(3))


def test_outlier_removal_drops_isolated_points():
    from ipmap.fusion.voxels import remove_outliers

    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 1, (2000, 2)), np.zeros(2000)]
    pts = np.vstack([plane, [[5.0, 5.0, 5.0]]])
    kept = pts[remove_outliers(pts, 20, 2.0)]
    assert len(kept) < len(pts) and not np.any(np.all(kept == 5.0, axis=1))


@pytest.mark.parametrize("voxel", ["0", "-1"])
def test_bad_voxel_size(demo_scene, tmp_path, voxel):
    from tests.support import assert_clean_error

    r = run_cli("fuse", demo_scene, "-o", tmp_path / "x.ply", "--voxel-size", voxel)
    assert_clean_error(r, f"--voxel-size must be a positive number, got {float(voxel)}")


def _shifted(seq, dx_m: float, dy_m: float):
    import dataclasses

    T = seq.T_world_cam.copy()
    T[:, 0, 3] += dx_m
    T[:, 1, 3] += dy_m
    return dataclasses.replace(seq, T_world_cam=T, T_world_base=None)


def test_points_beyond_the_voxel_keys_reach_are_refused(demo_scene, tmp_path):
    """21 bits per axis hold +-2^20 voxels (52 km at 5 cm): UTM-sized poses used to wrap
    around and merge with voxels far away, silently."""
    from ipmap.errors import DataError
    from ipmap.fusion.voxels import KEY_REACH, VoxelTable

    seq = open_source(demo_scene, SourceConfig(max_frames=3))
    cfg = FusionConfig(voxel_size_m=0.05)
    with pytest.raises(
        DataError, match=r"frame 0: points may reach \(at its largest depth\) 5\d+ m on x, beyond"
    ):
        fuse(_shifted(seq, 500_000.0, 0.0), cfg)
    with pytest.raises(DataError, match="on y"):
        fuse(_shifted(seq, 0.0, -60_000.0), cfg)
    with pytest.raises(DataError, match="larger voxels"):
        fuse(seq, FusionConfig(voxel_size_m=1e-6))
    # 40 km out is inside the reach: the same cloud, moved by exactly the shift
    near = fuse(_shifted(seq, 40_000.0, 0.0), cfg)
    base = fuse(seq, cfg)
    assert len(near.points) == pytest.approx(len(base.points), rel=0.01)
    # float images in a camera whose depth unit is not 1 m reach as far as the depth limit
    from ipmap.geometry.camera import Camera

    cam = Camera(64, 48, 50.0, 50.0, 32.0, 24.0, 0.001)
    integ = FrameIntegrator(cam, FusionConfig(voxel_size_m=1e-4, max_depth_m=200.0))
    frame = np.full((48, 64), np.nan, np.float32)
    frame[24, 32] = 150_000.0  # 150 m in millimetre units: valid, and beyond the +-104.9 m
    with pytest.raises(DataError, match="on z"):
        integ.integrate(integ.new_table(), frame, np.eye(4))
    # points handed over directly (the TSDF path) are checked too
    table = VoxelTable(0.05)
    with pytest.raises(DataError, match="on z"):
        table.add_points(np.array([[0.0, 0.0, (KEY_REACH + 5) * 0.05]]))
    # from the command line: one clean line naming the frame
    far = tmp_path / "far"
    import shutil

    shutil.copytree(demo_scene, far)
    odom = far / "odom_ground_truth.txt"
    rows = [line.strip(" []").split(",") for line in odom.read_text().splitlines() if line]
    odom.write_text("".join(f"[{float(r[0]) + 5e5}, {','.join(r[1:])}]\n" for r in rows))
    r = run_cli("fuse", far, "-o", tmp_path / "far.ply", "--max-frames", "2")
    assert_clean_error(r, "frame 0", "beyond the")
    assert not (tmp_path / "far.ply").exists()
