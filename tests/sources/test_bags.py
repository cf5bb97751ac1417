"""ROS bag sources: bags written here with known poses and depth, and the shared recordings."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from ipmap.config import SourceConfig
from ipmap.errors import BagError, ConfigError, DataError
from ipmap.geometry.transforms import (
    interpolate_poses,
    invert,
    matrix_to_translation_quat,
    rotation_angle,
)
from ipmap.sources import detect, open_source
from tests.support import assert_clean_error, run_cli, shared
from tests.support.bags import BagWriter

T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000  # 10 Hz images


@dataclass
class Recording:
    """Ground truth of a small synthetic recording (the demo garage at 160x90)."""

    camera: object
    depth_mm: list
    depth_m: list
    T_world_base: np.ndarray
    T_base_cam: np.ndarray

    @property
    def n(self) -> int:
        return len(self.depth_mm)

    @property
    def T_world_cam(self) -> np.ndarray:
        return self.T_world_base @ self.T_base_cam

    def stamp(self, i: int) -> int:
        return T0_NS + i * PERIOD_NS

    def base_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Base poses between frames: linear translation + slerp (what TF lookups assume)."""
        frame_t = np.array([self.stamp(i) - T0_NS for i in range(self.n)]) * 1e-9
        query = (np.asarray(stamps_ns) - T0_NS) * 1e-9
        T, ok = interpolate_poses(frame_t, self.T_world_base, query, 1.0)
        assert ok.all()
        return T


@pytest.fixture(scope="module")
def rec() -> Recording:
    from ipmap.sim.synth import DEMO_CAMERA, build_raycasting_scene, make_scene, render_depth

    spec = make_scene(3)
    scene = build_raycasting_scene(spec)
    cam = DEMO_CAMERA.with_size(160, 90)
    T_wb = spec.base_poses(120)[:12]  # neighbouring frames a few cm apart
    T_bc = spec.T_base_cam()
    mm, metres = [], []
    for T in T_wb:
        d = render_depth(scene, cam, T @ T_bc)
        m = np.where(d > 0, np.round(d * 1000.0), 0).astype(np.uint16)
        mm.append(m)
        f = m.astype(np.float32) / 1000.0
        f[m == 0] = np.nan
        metres.append(f)
    return Recording(cam, mm, metres, T_wb, T_bc)


def write_bag(
    path: Path,
    kind: str,
    rec: Recording,
    *,
    depth: str = "16UC1",
    poses: str = "tf",
    frames: range | None = None,
    tf_skip: set | None = None,
    image_stamp=None,
    bigendian: bool = False,
    pad: int = 0,
    T_map_odom=None,
    extra_depth_topic: bool = False,
    with_info: bool = True,
    shuffle_tf: bool = False,
) -> Path:
    """One recording: depth on /camera/depth, CameraInfo, and poses by TF (odom->base_link at
    twice the image rate + static base_link->camera), /odom, or a PoseStamped."""
    cam = rec.camera
    frames = frames if frames is not None else range(rec.n)
    with BagWriter(path, kind) as w:
        if poses in ("tf", "odom", "amcl"):
            static = [("base_link", "camera", rec.T_base_cam)]
            if T_map_odom is not None:
                static.append(("map", "odom", T_map_odom))
            w.tf(rec.stamp(frames[0]) - 200_000_000, static, static=True)
        if poses == "tf":
            ks = [
                k
                for k in range(2 * frames[0], 2 * frames[-1] + 1)
                if not tf_skip or k not in tf_skip
            ]
            t = np.array([T0_NS + k * PERIOD_NS // 2 for k in ks])
            T = rec.base_at(t)
            order = np.random.default_rng(0).permutation(len(ks)) if shuffle_tf else range(len(ks))
            for j, o in enumerate(order):
                # Out-of-order stamps: sample o is logged in slot j.
                w.tf(int(t[o]), [("odom", "base_link", T[o])], log_ns=int(t[j]) + 3_000_000)
        for i in frames:
            s = rec.stamp(i)
            hs = image_stamp(i) if image_stamp else s
            if with_info:
                w.camera_info(
                    "/camera/depth/camera_info",
                    hs,
                    cam.width,
                    cam.height,
                    cam.fx,
                    cam.fy,
                    cam.cx,
                    cam.cy,
                    "camera",
                )
            if depth in ("16UC1", "mono16"):
                w.image(
                    "/camera/depth/image_raw",
                    hs,
                    rec.depth_mm[i],
                    depth,
                    "camera",
                    log_ns=s + 15_000_000,
                    bigendian=bigendian,
                    pad=pad,
                )
            elif depth == "32FC1":
                w.image(
                    "/camera/depth/image_raw",
                    hs,
                    rec.depth_m[i],
                    "32FC1",
                    "camera",
                    log_ns=s + 15_000_000,
                    bigendian=bigendian,
                    pad=pad,
                )
            elif depth == "compressed":
                w.compressed_depth(
                    "/camera/depth/image_raw/compressedDepth",
                    hs,
                    rec.depth_mm[i],
                    "camera",
                    log_ns=s + 15_000_000,
                )
            elif depth == "compressed32":
                w.compressed_depth(
                    "/camera/depth/image_raw/compressedDepth",
                    hs,
                    rec.depth_mm[i],
                    "camera",
                    log_ns=s + 15_000_000,
                    float_m=rec.depth_m[i],
                )
            if extra_depth_topic:
                w.image(
                    "/camera2/depth/image_raw",
                    hs,
                    rec.depth_mm[i],
                    "16UC1",
                    "camera",
                    log_ns=s + 16_000_000,
                )
            if poses == "odom":
                w.odometry("/odom", s, "odom", "base_link", rec.T_world_base[i])
            elif poses == "pose_camera":
                w.pose_stamped("/camera_pose", s, "odom", rec.T_world_cam[i], log_ns=s + 1)
            elif poses == "amcl":
                w.pose_with_covariance("/amcl_pose", s, "map", rec.T_world_base[i])
            elif poses == "pose_base":
                w.pose_stamped("/base_pose", s, "odom", rec.T_world_base[i], log_ns=s + 1)
    return path


def bag_name(tmp_path: Path, kind: str, stem: str = "rec") -> Path:
    return tmp_path / (f"{stem}.bag" if kind == "ros1" else stem)


def assert_poses(seq, T_expected: np.ndarray, tol_m: float = 1e-9, tol_rad: float = 1e-9):
    assert len(seq) == len(T_expected)
    dt = np.linalg.norm(seq.T_world_cam[:, :3, 3] - T_expected[:, :3, 3], axis=1)
    # Matrix entries, not an arccos angle (whose precision near 0 is only ~1e-8 rad).
    dr = np.abs(seq.T_world_cam[:, :3, :3] - T_expected[:, :3, :3]).max(axis=(1, 2))
    assert dt.max() <= tol_m, dt.max()
    assert dr.max() <= tol_rad, dr.max()


CASES = [
    ("ros1", "16UC1", "tf", {}),
    ("ros1", "16UC1", "tf", {"bigendian": True, "pad": 6}),
    ("ros1", "mono16", "pose_camera", {}),
    ("sqlite3", "32FC1", "pose_camera", {}),
    ("sqlite3", "32FC1", "tf", {"bigendian": True}),
    ("mcap", "compressed", "odom", {}),
    ("mcap", "16UC1", "tf", {"shuffle_tf": True}),
    ("sqlite3", "compressed", "amcl", {}),
]


@pytest.mark.parametrize(("kind", "depth", "poses", "extra"), CASES)
def test_written_bag_poses_and_depth_exact(tmp_path, rec, kind, depth, poses, extra):
    path = write_bag(bag_name(tmp_path, kind), kind, rec, depth=depth, poses=poses, **extra)
    assert detect(path) == "rosbag"
    seq = open_source(path)
    assert seq.dropped == {}
    assert_poses(seq, rec.T_world_cam)
    assert np.allclose(seq.timestamps_s, [rec.stamp(i) * 1e-9 for i in range(rec.n)])
    assert (seq.camera.width, seq.camera.height, seq.camera.fx) == (160, 90, rec.camera.fx)
    if poses in ("tf", "odom", "amcl"):
        assert np.allclose(seq.T_base_cam, rec.T_base_cam, atol=1e-12)
        assert np.allclose(seq.T_world_base, rec.T_world_base, atol=1e-9)
    frames = list(seq.frames())
    for f in frames:
        if depth == "32FC1":
            ref = rec.depth_m[f.index]
            assert f.depth.dtype == np.float32
            assert np.array_equal(np.isnan(f.depth), np.isnan(ref))
            assert np.array_equal(f.depth[~np.isnan(ref)], ref[~np.isnan(ref)])
        else:
            assert f.depth.dtype == np.uint16
            assert np.array_equal(f.depth, rec.depth_mm[f.index])
    # Random access (one seek per image) gives the same images as the stream.
    j = len(seq) // 2
    assert np.array_equal(seq.frame(j).depth, frames[j].depth, equal_nan=True)


def test_compressed_depth_32fc1_inverse_quantisation(tmp_path, rec):
    path = write_bag(tmp_path / "q", "mcap", rec, depth="compressed32", poses="odom")
    seq = open_source(path)
    assert seq.camera.depth_scale_m == 1.0
    f = seq.frame(3)
    ref = rec.depth_m[3]
    ok = np.isfinite(ref)
    assert np.array_equal(np.isfinite(f.depth), ok)
    v = np.round(100.0 / ref[ok] + 0.5)  # the writer's quantisation, decoded independently
    assert np.allclose(f.depth[ok], 100.0 / (v - 0.5), rtol=1e-6)


def test_peek_header_matches_deserialised_header(tmp_path, rec):
    from rosbags.highlevel import AnyReader

    from ipmap.sources.rosbag import peek_header

    for kind in ("ros1", "sqlite3"):
        path = write_bag(bag_name(tmp_path, kind), kind, rec, frames=range(2))
        with AnyReader([path]) as r:
            for c, _, raw in r.messages():
                m = r.deserialize(raw, c.msgtype)
                if hasattr(m, "header"):
                    stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                    assert peek_header(raw, kind == "ros1") == (stamp, m.header.frame_id)


def test_tf_gap_and_late_start_drop_frames_and_count_them(tmp_path, rec):
    # TF (every 50 ms) starts at frame 1 and has a hole around frames 4-6.
    skip = {0, 1} | set(range(7, 14))
    path = write_bag(tmp_path / "gap.bag", "ros1", rec, tf_skip=skip)
    seq = open_source(path)
    kept = [1, 2, 3, 7, 8, 9, 10, 11]
    assert list(seq.source_indices) == kept
    assert sum(seq.dropped.values()) == rec.n - len(kept)
    (reason,) = seq.dropped
    assert "odom->base_link" in reason and "20 ms" in reason
    assert_poses(seq, rec.T_world_cam[kept])
    # A wider tolerance bridges the hole (nearest sample 50 ms away) but never extrapolates.
    wide = open_source(path, SourceConfig(sync_tolerance_s=0.2))
    assert 0 not in wide.source_indices and 5 in wide.source_indices


def test_pose_topic_starting_late(tmp_path, rec):
    path = tmp_path / "late"
    with BagWriter(path, "sqlite3") as w:
        for i in range(rec.n):
            s = rec.stamp(i)
            w.camera_info(
                "/depth/camera_info",
                s,
                160,
                90,
                rec.camera.fx,
                rec.camera.fy,
                rec.camera.cx,
                rec.camera.cy,
                "camera",
            )
            w.image("/depth", s, rec.depth_mm[i], "16UC1", "camera")
            if i >= 3:
                w.pose_stamped("/camera_pose", s, "odom", rec.T_world_cam[i])
    seq = open_source(path)
    assert list(seq.source_indices) == list(range(3, rec.n))
    assert list(seq.dropped.values()) == [3]
    assert "/camera_pose" in next(iter(seq.dropped))


def test_sync_by_log_time(tmp_path, rec):
    # A driver that leaves header stamps at zero: only log times can be matched.
    path = write_bag(tmp_path / "zero.bag", "ros1", rec, poses="tf", image_stamp=lambda i: 0)
    with pytest.raises(DataError, match="no depth image"):
        open_source(path)
    seq = open_source(path, SourceConfig(time_source="log", sync_tolerance_s=0.03))
    # Log times are 15 ms late for images and 3 ms for TF: poses are interpolated 12 ms off,
    # and the last image, logged after the last transform, is not extrapolated.
    assert len(seq) == rec.n - 1 and sum(seq.dropped.values()) == 1
    late = np.array([rec.stamp(i) + 12_000_000 for i in range(rec.n - 1)])
    assert_poses(seq, rec.base_at(late) @ rec.T_base_cam, tol_m=1e-9, tol_rad=1e-9)


def test_two_ros1_files_are_one_recording(tmp_path, rec):
    a = write_bag(tmp_path / "a.bag", "ros1", rec, frames=range(0, 6))
    b = write_bag(tmp_path / "b.bag", "ros1", rec, frames=range(6, rec.n))
    seq = open_source([b, a])
    assert len(seq) == rec.n - 0  # frame 5/6 boundary: TF of each file covers its frames
    assert_poses(seq, rec.T_world_cam)
    depths = [f.depth for f in seq.frames()]
    assert all(np.array_equal(d, rec.depth_mm[i]) for i, d in enumerate(depths))


def test_ambiguous_depth_topics_are_listed(tmp_path, rec):
    path = write_bag(tmp_path / "two.bag", "ros1", rec, extra_depth_topic=True)
    with pytest.raises(BagError) as err:
        open_source(path)
    msg = str(err.value)
    assert "/camera/depth/image_raw" in msg and "/camera2/depth/image_raw" in msg
    assert "choose one with depth_topic" in msg and "12 msgs" in msg
    seq = open_source(path, SourceConfig(depth_topic="/camera2/depth/image_raw"))
    assert len(seq) == rec.n


def test_pose_of_base_with_extrinsic_option(tmp_path, rec):
    path = write_bag(tmp_path / "base", "mcap", rec, poses="pose_base")
    # Without the extrinsic the PoseStamped is taken as the camera pose (and said so).
    seq = open_source(path)
    assert any("taken as the pose of the camera" in n for n in seq.notes)
    assert_poses(seq, rec.T_world_base)
    t, q = matrix_to_translation_quat(rec.T_base_cam)
    cfg = SourceConfig(extrinsic=(*t, *q))
    seq = open_source(path, cfg)
    assert_poses(seq, rec.T_world_cam, tol_m=1e-9, tol_rad=1e-7)
    assert np.allclose(seq.T_world_base, rec.T_world_base, atol=1e-9)
    # The same extrinsic from an iPlanner camera_extrinsic.txt.
    f = tmp_path / "camera_extrinsic.txt"
    f.write_text(repr([float(v) for v in (*q, *t)]) + "\n")
    seq2 = open_source(path, replace(cfg, extrinsic=str(f)))
    assert np.allclose(seq2.T_world_cam, seq.T_world_cam, atol=1e-12)
    with pytest.raises(ConfigError, match="unit"):
        open_source(path, SourceConfig(extrinsic=(0, 0, 0, 0, 0, 0, 2)))


def test_world_frame_through_static_chain(tmp_path, rec):
    from ipmap.geometry.transforms import pose_matrix

    T_map_odom = pose_matrix(np.array([5.0, -2.0, 0.3]), np.array([0, 0, np.sin(0.4), np.cos(0.4)]))
    path = write_bag(tmp_path / "odom", "mcap", rec, poses="odom", T_map_odom=T_map_odom)
    seq = open_source(path)  # default world: the odometry's frame
    assert_poses(seq, rec.T_world_cam)
    seq = open_source(path, SourceConfig(world_frame="map"))
    assert_poses(seq, T_map_odom @ rec.T_world_cam, tol_m=1e-9, tol_rad=1e-9)
    with pytest.raises(BagError, match="no frame 'nowhere'"):
        open_source(path, SourceConfig(world_frame="nowhere"))


def test_missing_camera_info_needs_intrinsics(tmp_path, rec):
    path = write_bag(tmp_path / "noinfo.bag", "ros1", rec, with_info=False)
    with pytest.raises(BagError, match=r"pass intrinsics=\(fx, fy, cx, cy\)"):
        open_source(path)
    c = rec.camera
    seq = open_source(path, SourceConfig(intrinsics=(c.fx, c.fy, c.cx, c.cy)))
    assert seq.camera.fx == c.fx and len(seq) == rec.n


def test_bad_image_messages_fail_cleanly(tmp_path, rec):
    path = tmp_path / "short.bag"
    with BagWriter(path, "ros1") as w:
        w.tf(T0_NS, [("odom", "camera", np.eye(4))], static=True)
        w.pose_stamped("/pose", T0_NS, "odom", np.eye(4))
        w.image(
            "/depth",
            T0_NS,
            rec.depth_mm[0],
            "16UC1",
            "camera",
            data=rec.depth_mm[0].tobytes()[:1000],
        )
    r = run_cli("fuse", path, "-o", tmp_path / "x.ply", "--intrinsics", "100,100,80,45")
    assert_clean_error(r, "short.bag", "topic /depth", "1000 bytes")
    assert not (tmp_path / "x.ply").exists()
    path = tmp_path / "rgb.bag"
    with BagWriter(path, "ros1") as w:
        w.image("/depth", T0_NS, rec.depth_mm[0], "bgr8", "camera")
    r = run_cli("fuse", path, "-o", tmp_path / "x.ply", "--depth-topic", "/depth")
    assert_clean_error(r, "unsupported depth encoding 'bgr8'")


def test_cli_fuse_inspect_extract_and_build_from_a_bag(tmp_path, rec):
    path = write_bag(tmp_path / "rec.bag", "ros1", rec)
    r = run_cli("inspect", path)
    assert r.exit_code == 0, r.output
    for text in (
        "/camera/depth/image_raw",
        "sensor_msgs/msg/Image",
        "odom",
        "base_link",
        "camera  (static, /tf_static)",
        "20.00 Hz",
        "12 frames with poses",
    ):
        assert text in r.output, (text, r.output)
    r = run_cli("inspect", path, "--json")
    report = json.loads(r.output)
    assert report["selection"]["frames_with_pose"] == rec.n

    r = run_cli("fuse", path, "-o", tmp_path / "c.ply", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["frames_used"] == rec.n

    out = tmp_path / "collected"
    r = run_cli("extract", path, "-o", out, "--stride", "2")
    assert r.exit_code == 0, r.output
    seq = open_source(out)  # an iPlanner folder now
    assert seq.kind == "iplanner" and len(seq) == 6
    assert_poses(seq, rec.T_world_cam[::2], tol_m=1e-9, tol_rad=1e-7)
    assert np.allclose(seq.T_world_base, rec.T_world_base[::2], atol=1e-9)
    assert all(np.array_equal(f.depth, rec.depth_mm[2 * f.index]) for f in seq.frames())
    meta = json.loads((out / "ipmap_source.json").read_text())
    assert meta["source_config"]["stride"] == 2 and meta["ipmap_version"]
    assert len((out / "timestamps.txt").read_text().split()) == 6
    r = run_cli("extract", path, "-o", out)
    assert_clean_error(r, "already exists", "--overwrite")

    r = run_cli("build-cost-map", path, "-o", tmp_path / "map", "--resolution", "0.1")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "map" / "map.h5").is_file()
    r = run_cli("export-dataset", path, "--map", tmp_path / "map", "-o", tmp_path / "ds", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["environment"] == "rec"
    r = run_cli("validate", tmp_path / "ds")
    assert r.exit_code == 0, r.output


def test_extract_of_float_bag_writes_millimetres(tmp_path, rec):
    path = write_bag(tmp_path / "f", "sqlite3", rec, depth="32FC1", poses="pose_camera")
    out = tmp_path / "out"
    from ipmap.sources.extract import extract

    summary = extract(path, out)
    assert "identity extrinsic" in summary["poses"]
    seq = open_source(out)
    assert_poses(seq, rec.T_world_cam, tol_m=1e-9, tol_rad=1e-7)
    assert np.array_equal(seq.frame(4).depth, rec.depth_mm[4])


def test_failed_extract_leaves_no_folder(tmp_path, rec):
    path = tmp_path / "bad.bag"
    with BagWriter(path, "ros1") as w:
        w.tf(T0_NS, [("odom", "camera", np.eye(4))], static=True)
        w.pose_stamped("/pose", T0_NS, "odom", np.eye(4))
        w.pose_stamped("/pose", T0_NS + PERIOD_NS, "odom", np.eye(4))
        w.image("/depth", T0_NS, rec.depth_mm[0], "16UC1", "camera")
        w.image("/depth", T0_NS + PERIOD_NS, rec.depth_mm[1], "16UC1", "camera", data=b"\0" * 10)
    r = run_cli("extract", path, "-o", tmp_path / "out", "--intrinsics", "100,100,80,45")
    assert_clean_error(r, "topic /depth", "10 bytes")
    assert not any(tmp_path.glob("*out*"))


# -- shared recordings ------------------------------------------------------------------------

BAGS_3DMATCH = ["ros1_raw.bag", "ros2_compressed.mcap", "ros2_float.db3"]


@pytest.mark.parametrize("name", BAGS_3DMATCH)
def test_3dmatch_bags_match_truth(name):
    import cv2

    root = shared("bags_3dmatch")
    truth = json.loads((root / "truth.json").read_text())
    seq = open_source(root / name)
    assert len(seq) == len(truth["frames"]) == 5 and seq.dropped == {}
    assert np.allclose(seq.camera.K, truth["K"])
    for f in seq.frames():
        tr = truth["frames"][f.index]
        assert abs(f.timestamp_s - tr["stamp_ns"] * 1e-9) < 1e-6
        T_c = np.array(tr["camera_to_world"])
        dt = np.linalg.norm(f.T_world_cam[:3, 3] - T_c[:3, 3])
        dr = rotation_angle(f.T_world_cam, T_c)
        # The MCAP's odometry is sampled 7 ms after each image on a trajectory with corners
        # at the frames; interpolating it across the 2 -> 116 -> 422 jumps is off by < 1 mm.
        exact = name != "ros2_compressed.mcap" or f.index in (0, 1, 4)
        assert dt <= (1e-5 if exact else 2e-3), (f.index, dt)
        assert dr <= (1e-5 if exact else 2e-3), (f.index, dr)
        if f.T_world_base is not None:
            T_b = np.array(tr["base_to_world"])
            assert np.linalg.norm(f.T_world_base[:3, 3] - T_b[:3, 3]) <= (1e-5 if exact else 2e-3)
        png = cv2.imread(str(root / truth["source_dir"] / tr["depth_png"]), cv2.IMREAD_UNCHANGED)
        invalid = (png == 0) | (png == 65535)
        if f.depth.dtype == np.float32:
            assert np.array_equal(np.isnan(f.depth), invalid)
            assert np.array_equal(f.depth[~invalid], (png[~invalid] / 1000.0).astype(np.float32))
        else:
            assert np.array_equal(f.depth, np.where(invalid, 0, png))
    if name != "ros2_float.db3":
        assert np.allclose(seq.T_base_cam, truth["extrinsic_camera_to_base"], atol=1e-9)


def test_3dmatch_bag_fuses_like_the_folder(tmp_path):
    from ipmap.config import FusionConfig
    from ipmap.fusion.voxels import fuse

    bag = open_source(shared("bags_3dmatch", "ros1_raw.bag"))
    folder = open_source(shared("3dmatch", "seq-01"))
    cfg = FusionConfig(voxel_size_m=0.05)
    a, b = fuse(bag, cfg), fuse(folder, cfg)
    assert a.frames_used == b.frames_used == 5
    # Same depth; poses differ only by the re-orthonormalisation (~1e-6).
    assert abs(len(a.points) - len(b.points)) <= 0.002 * len(b.points)
    assert a.points_integrated == b.points_integrated


MISC = [
    ("evo/tf_example.bag", "no depth image topic"),
    ("evo/tf_example", "no depth image topic"),
    ("evo/nav2_turtlebot.mcap", "no depth image topic"),
    ("evo/ROS_example.bag", "no depth image topic"),
    ("rosbag2/rosbag2_py/test/resources/mcap/wbag", "no depth image topic"),
    ("rosbag2/rosbag2_py/test/resources/sqlite3/wbag", "no depth image topic"),
    ("rosbag2/rosbag2_py/test/resources/sqlite3/talker", "no depth image topic"),
    ("rosbag2/rosbag2_py/test/resources/mcap/talker", "no depth image topic"),
    ("rosbag2/rosbag2_tests/resources/mcap/cdr_test", "no depth image topic"),
    ("rosbag2/rosbag2_tests/resources/sqlite3/cdr_test", "no depth image topic"),
    ("rosbag2/ros2bag/test/resources/empty_bag", "holds no messages"),
    ("rosbagjs/fixtures/example.bag", "no depth image topic"),
    ("rosbagjs/fixtures/example-bz2.bag", "no depth image topic"),
    ("rosbagjs/fixtures/example-lz4.bag", "no depth image topic"),
    ("rosbagjs/fixtures/example-unsorted-chunks.bag", "no depth image topic"),
    ("rosbagjs/fixtures/no-messages.bag", "holds no messages"),
    ("rosbags_rs/tests/test_bags/test_bag_mcap", "no depth image topic"),
    ("rosbags_rs/tests/test_bags/test_bag_sqlite3", "no depth image topic"),
]


@pytest.mark.parametrize(("rel", "error"), MISC)
def test_public_fixtures_are_read_or_rejected_cleanly(tmp_path, rel, error):
    path = shared("bags_misc", *rel.split("/"))
    r = run_cli("inspect", path)
    assert r.exit_code == 0, r.output
    assert "as a depth source: not usable" in r.output and error in r.output
    r = run_cli("fuse", path, "-o", tmp_path / "x.ply")
    assert_clean_error(r, path.name, error)


def test_rosbags_rs_image_with_too_little_data():
    path = shared("bags_misc", "rosbags_rs", "tests", "test_bags", "test_bag_mcap")
    from ipmap.sources.ros_depth import decode_image
    from ipmap.sources.rosbag import open_reader

    with open_reader([path]) as reader:
        conn = next(c for c in reader.connections if c.topic == "/test/sensor_msgs/image")
        _, _, raw = next(reader.messages(connections=[conn]))
        msg = reader.deserialize(raw, conn.msgtype)
    msg.encoding = "16UC1"  # the real one (rgb8) is refused earlier, by encoding
    with pytest.raises(BagError, match=r"topic /test/sensor_msgs/image: image data is 30 bytes"):
        decode_image(msg, "/test/sensor_msgs/image")


def test_split_bag_without_embedded_types_reads_all_messages():
    from ipmap.sources.rosbag import inspect_bag

    path = shared("bags_misc", "rosbag2", "rosbag2_py", "test", "resources", "sqlite3", "wbag")
    report = inspect_bag(path)
    assert report["messages"] == 6074
    assert sum(t["count"] for t in report["topics"]) == 6074


def test_legacy_tf_message_type_builds_the_tree():
    from ipmap.sources.rosbag import inspect_bag

    report = inspect_bag(shared("bags_misc", "rosbagjs", "fixtures", "example-lz4.bag"))
    tree = "\n".join(report["tf_tree"])
    assert "turtle1  (1344 samples" in tree and "carrot  (static" in tree


def test_nav2_tf_tree_agrees_with_odometry():
    """/tf odom->base_link and /odom come from the same simulated odometry."""
    from ipmap.sources.rosbag import TF_TYPES, catalogue, gather, open_reader

    path = shared("bags_misc", "evo", "nav2_turtlebot.mcap")
    with open_reader([path]) as reader:
        topics = catalogue(reader)
        g = gather(reader, topics, None, None, [topics["/odom"]], use_log_time=False)
        assert any(t.msgtype in TF_TYPES for t in topics.values())
    tree = g.tree
    cams = [f for f in tree.frames() if "optical" in f]
    assert cams, sorted(tree.frames())
    # Static chain from base_link to each optical frame: a proper rotation with z forward-ish.
    for cam in cams:
        assert tree.is_static("base_link", cam)
        T, ok, _ = tree.lookup("base_link", cam, np.array([0.0]), 0.02)
        assert ok.all() and abs(np.linalg.det(T[0, :3, :3]) - 1) < 1e-9
    rec = g.poses["/odom"]
    stamps = np.array(rec["stamps"])
    T_tf, ok, _ = tree.lookup("odom", "base_link", stamps, 0.02)
    assert ok.mean() > 0.9
    rows = np.array(rec["rows"])[ok]
    from ipmap.geometry.transforms import pose_matrix

    T_odom = pose_matrix(rows[:, :3], rows[:, 3:])
    err = np.linalg.norm(T_tf[ok][:, :3, 3] - T_odom[:, :3, 3], axis=1)
    assert np.median(err) < 0.01, np.median(err)
    # map -> base_link resolves through the dynamic map->odom edge too.
    T_map, ok_map, dropped = tree.lookup("map", "base_link", stamps, 0.5)
    assert ok_map.any() and np.allclose(T_map[ok_map][:, 3], (0, 0, 0, 1))
    assert invert(T_map[ok_map]).shape == T_map[ok_map].shape
