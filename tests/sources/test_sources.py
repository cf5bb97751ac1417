from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ipmap.config import SourceConfig
from ipmap.errors import FormatError, InputError
from ipmap.formats.iplanner_text import parse_number_line
from ipmap.sim.synth import load_scene_spec
from ipmap.sources import detect, open_source
from tests.support import assert_clean_error, run_cli, shared


def small_copy(scene: Path, dst: Path, n: int = 4) -> Path:
    """The first n frames of the demo scene as a fresh iPlanner folder."""
    (dst / "depth").mkdir(parents=True)
    for i in range(n):
        shutil.copy(scene / "depth" / f"{i}.png", dst / "depth" / f"{i}.png")
    lines = (scene / "odom_ground_truth.txt").read_text().splitlines()[:n]
    (dst / "odom_ground_truth.txt").write_text("\n".join(lines) + "\n")
    for name in ("depth_intrinsic.txt", "camera_extrinsic.txt", "scene.json"):
        shutil.copy(scene / name, dst / name)
    return dst


# --- parsing ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text", ["[1, 2.5, -3e-2]", "(1, 2.5, -3e-2)", " 1 2.5 -3e-2\n", "[1,2.5,-3e-2]"]
)
def test_number_line_forms(text):
    np.testing.assert_allclose(parse_number_line(text, "f", 1, (3,)), [1, 2.5, -0.03])


@pytest.mark.parametrize(
    "text,msg",
    [
        ("[1, 2]", "expected 3 numbers, found 2"),
        ("[1, 2, x]", "'x' is not a number"),
        ("[1, 2, nan]", "non-finite value"),
        ("[1, 2, 3)", "mismatched brackets"),
        ("[1, 2, __import__('os')]", "not a number"),
    ],
)
def test_number_line_rejects(text, msg):
    with pytest.raises(FormatError, match="f:7"):
        parse_number_line(text, "f", 7, (3,))
    with pytest.raises(FormatError, match=msg.replace("(", r"\(")):
        parse_number_line(text, "f", 7, (3,))


# --- folder kinds -----------------------------------------------------------------------


def test_iplanner_folder_exact_pose(demo_scene):
    seq = open_source(demo_scene)
    assert seq.kind == "iplanner" and len(seq) == 40
    spec = load_scene_spec(demo_scene)
    np.testing.assert_allclose(seq.T_world_cam, spec.base_poses(40) @ spec.T_base_cam(), atol=1e-9)
    f = seq.frame(3)
    assert f.depth.dtype == np.uint16 and f.depth.shape == (360, 640)
    assert seq.camera.fx == pytest.approx(205.4696)


def test_iplanner_compat_pose_differs_when_base_rotates(demo_scene):
    exact = open_source(demo_scene)
    compat = open_source(demo_scene, SourceConfig(iplanner_compat=True))
    # Rotations agree on flat ground (no pitch), but the extrinsic translation is not rotated.
    np.testing.assert_allclose(
        compat.T_world_cam[:, :3, :3], exact.T_world_cam[:, :3, :3], atol=1e-9
    )
    gap = np.linalg.norm(compat.T_world_cam[:, :3, 3] - exact.T_world_cam[:, :3, 3], axis=1)
    assert gap.max() > 0.3


def test_7scenes_folder_and_parent(tmp_path):
    base = shared("3dmatch")
    for p in (base, base / "seq-01"):
        seq = open_source(p)
        assert seq.kind == "7scenes" and len(seq) == 5
        assert seq.camera.fx == pytest.approx(570.342205)
        np.testing.assert_array_equal(seq.source_indices, np.arange(5))
    pose0 = np.loadtxt(base / "seq-01" / "frame-000000.pose.txt")
    np.testing.assert_allclose(seq.T_world_cam[0], pose0, atol=1e-5)


def test_7scenes_65535_is_invalid(tmp_path):
    src = shared("3dmatch")
    d = tmp_path / "s"
    d.mkdir()
    shutil.copy(src / "camera-intrinsics.txt", d)
    depth = cv2.imread(str(src / "seq-01" / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    depth[:10, :10] = 65535
    cv2.imwrite(str(d / "frame-000000.depth.png"), depth)
    shutil.copy(src / "seq-01" / "frame-000000.pose.txt", d)
    z = open_source(d).frame(0).depth_m()
    assert np.isnan(z[:10, :10]).all()


def make_tum(scene: Path, dst: Path, gap_after: int | None = None) -> Path:
    """A TUM folder from the demo scene: depth x5 (scale 5000), ground truth at 4x the frame
    rate with stamps offset from the images; optionally a ground-truth gap."""
    from ipmap.geometry.transforms import interpolate_poses, matrix_to_translation_quat

    seq = open_source(scene)
    n = 8
    (dst / "depth").mkdir(parents=True)
    img_t = 100.0 + np.arange(n) * 0.1 + 0.003
    lines = ["# depth maps", "# timestamp filename"]
    for i in range(n):
        mm = seq.frame(i).depth.astype(np.float64)
        scaled = (mm * 5).clip(0, 65535).astype(np.uint16)
        cv2.imwrite(str(dst / "depth" / f"{img_t[i]:.6f}.png"), scaled)
        lines.append(f"{img_t[i]:.6f} depth/{img_t[i]:.6f}.png")
    (dst / "depth.txt").write_text("\n".join(lines) + "\n")
    pose_t = 100.0 + np.arange(n) * 0.1
    gt_t = np.arange(pose_t[0] - 0.05, pose_t[-1] + 0.06, 0.025)
    gt_T, _ = interpolate_poses(
        pose_t, seq.T_world_cam[:n], np.clip(gt_t, pose_t[0], pose_t[-1]), 1.0
    )
    rows = ["# ground truth trajectory"]
    for t, T in zip(gt_t, gt_T, strict=True):
        if gap_after is not None and img_t[gap_after] - 0.06 < t < img_t[gap_after] + 0.06:
            continue
        tr, q = matrix_to_translation_quat(T)
        rows.append(" ".join(f"{v:.9f}" for v in (t, *tr, *q)))
    (dst / "groundtruth.txt").write_text("\n".join(rows) + "\n")
    return dst


def test_tum_folder_interpolates_and_drops(demo_scene, tmp_path):
    d = make_tum(demo_scene, tmp_path / "rgbd_dataset_freiburg1_test", gap_after=5)
    assert detect(d) == "tum"
    seq = open_source(d)
    assert len(seq) == 7 and seq.dropped == {"no ground truth within 20 ms": 1}
    assert seq.camera.depth_scale_m == pytest.approx(1 / 5000)
    assert seq.camera.fx == pytest.approx(517.3)  # the published freiburg1 calibration
    ref = open_source(demo_scene)
    # Image stamps are 3 ms after the pose they were rendered at: the interpolated pose
    # must follow the (independently interpolated) trajectory to 0.1 mm.
    from ipmap.geometry.transforms import interpolate_poses

    pose_t = 100.0 + np.arange(8) * 0.1
    want, _ = interpolate_poses(pose_t, ref.T_world_cam[:8], pose_t + 0.003, 1.0)
    keep = [0, 1, 2, 3, 4, 6]  # frame 7 lies past the last rendered pose
    np.testing.assert_allclose(seq.T_world_cam[:6], want[keep], atol=1e-4)
    assert np.abs(seq.T_world_cam[0, :3, 3] - ref.T_world_cam[0, :3, 3]).max() > 1e-3
    z = seq.frame(0).depth_m()
    zr = ref.frame(0).depth_m()
    ok = np.isfinite(zr)
    np.testing.assert_allclose(z[ok], zr[ok], atol=1e-6)


def test_tum_needs_intrinsics(demo_scene, tmp_path):
    d = make_tum(demo_scene, tmp_path / "plain")
    r = run_cli("info", d)
    assert_clean_error(r, "no intrinsics", "--intrinsics")
    assert run_cli("info", d, "--intrinsics", "205.4696,205.4696,320.5,180.5").exit_code == 0


# TUM's published calibrations (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats),
# typed from the page rather than taken from ipmap's table.
TUM_PUBLISHED = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}


@pytest.mark.parametrize(
    "name,camera",
    [
        ("rgbd_dataset_freiburg1_xyz", "freiburg1"),
        ("rgbd_dataset_freiburg2_desk", "freiburg2"),
        ("fr3_long_office", "freiburg3"),
    ],
)
def test_tum_published_calibration_from_the_folder_name(demo_scene, tmp_path, name, camera):
    d = make_tum(demo_scene, tmp_path / name)
    seq = open_source(d)
    cam = seq.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx(TUM_PUBLISHED[camera])
    assert cam.depth_scale_m == pytest.approx(1 / 5000)
    # the summary says which calibration was used
    r = run_cli("info", d)
    assert r.exit_code == 0, r.output
    assert f"published {camera} calibration" in r.output
    assert f"fx {TUM_PUBLISHED[camera][0]}" in r.output


def test_tum_calibration_from_a_parent_folder(demo_scene, tmp_path):
    d = make_tum(demo_scene, tmp_path / "freiburg2" / "desk")
    assert open_source(d).camera.fx == pytest.approx(520.9)


def test_tum_intrinsics_file_and_option_win_over_the_folder_name(demo_scene, tmp_path):
    d = make_tum(demo_scene, tmp_path / "rgbd_dataset_freiburg1_room")
    (d / "intrinsics.txt").write_text("600 601 320 240\n")
    seq = open_source(d)
    assert (seq.camera.fx, seq.camera.fy) == (600.0, 601.0)
    assert any("intrinsics.txt" in n for n in seq.notes)
    seq = open_source(d, SourceConfig(intrinsics=(500.0, 500.0, 300.0, 200.0)))
    assert seq.camera.fx == 500.0 and "intrinsics: given" in seq.notes


def test_tum_folder_names_that_name_no_camera(demo_scene, tmp_path):
    from ipmap.sources.tum import freiburg_camera

    for name in ("xfr1", "fr12", "freiburg4_x", "rgbd_freiburg1_fr2"):
        assert freiburg_camera(tmp_path / name) is None, name


# --- bad input: one line, non-zero exit, no output ----------------------------------------


def _fuse_fails(src: Path, tmp_path: Path, *fragments: str):
    out = tmp_path / "out.ply"
    r = run_cli("fuse", src, "-o", out)
    line = assert_clean_error(r, *fragments)
    assert not out.exists()
    assert not list(tmp_path.glob(".out*"))
    return line


def test_malformed_odometry_line(demo_scene, tmp_path):
    d = small_copy(demo_scene, tmp_path / "env")
    lines = (d / "odom_ground_truth.txt").read_text().splitlines()
    lines[2] = "[1.0, 2.0, oops, 0, 0, 0, 1]"
    (d / "odom_ground_truth.txt").write_text("\n".join(lines) + "\n")
    _fuse_fails(d, tmp_path, "odom_ground_truth.txt:3", "'oops' is not a number")


def test_wrong_count_intrinsics(demo_scene, tmp_path):
    d = small_copy(demo_scene, tmp_path / "env")
    (d / "depth_intrinsic.txt").write_text("(205.0, 0.0, 320.5, 0.0, 205.0, 180.5)\n")
    _fuse_fails(d, tmp_path, "depth_intrinsic.txt:1", "expected 12 or 16 numbers, found 6")


def test_missing_extrinsic(demo_scene, tmp_path):
    d = small_copy(demo_scene, tmp_path / "env")
    (d / "camera_extrinsic.txt").unlink()
    _fuse_fails(d, tmp_path, "camera_extrinsic.txt", "not found")


def test_missing_depth_image(demo_scene, tmp_path):
    d = small_copy(demo_scene, tmp_path / "env")
    (d / "depth" / "2.png").unlink()
    _fuse_fails(d, tmp_path, "depth", "missing (first: 2.png)")


def test_eight_bit_png(demo_scene, tmp_path):
    d = small_copy(demo_scene, tmp_path / "env")
    cv2.imwrite(str(d / "depth" / "1.png"), np.zeros((360, 640), np.uint8))
    _fuse_fails(d, tmp_path, "1.png", "8-bit")


def test_unreadable_image(demo_scene, tmp_path):
    d = small_copy(demo_scene, tmp_path / "env")
    (d / "depth" / "3.png").write_bytes(b"\x89PNG not really")
    _fuse_fails(d, tmp_path, "3.png", "not a readable image")


@pytest.mark.parametrize(
    "quat,msg", [("0.0, 0.0, 0.0, 1.7", "not unit length"), ("0.0, inf, 0.0, 1.0", "non-finite")]
)
def test_bad_quaternion(demo_scene, tmp_path, quat, msg):
    d = small_copy(demo_scene, tmp_path / "env")
    lines = (d / "odom_ground_truth.txt").read_text().splitlines()
    lines[1] = f"[1.0, 2.0, 0.5, {quat}]"
    (d / "odom_ground_truth.txt").write_text("\n".join(lines) + "\n")
    _fuse_fails(d, tmp_path, "odom_ground_truth.txt:2", msg)


def test_not_a_source(tmp_path):
    (tmp_path / "empty").mkdir()
    _fuse_fails(tmp_path / "empty", tmp_path, "not a known source")
    _fuse_fails(tmp_path / "nothing", tmp_path, "no such file or folder")


def test_bad_7scenes_pose(tmp_path):
    src = shared("3dmatch")
    d = tmp_path / "s"
    d.mkdir()
    shutil.copy(src / "camera-intrinsics.txt", d)
    shutil.copy(src / "seq-01" / "frame-000000.depth.png", d)
    (d / "frame-000000.pose.txt").write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    _fuse_fails(d, tmp_path, "frame-000000.pose.txt", "not orthonormal")


def test_source_errors_are_input_errors(tmp_path):
    with pytest.raises(InputError):
        open_source(tmp_path / "missing")


def test_truncated_bag_is_a_clear_error(tmp_path):
    bag = tmp_path / "rec.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n")
    _fuse_fails(bag, tmp_path, "rec.bag", "cannot read bag")
    mcap = tmp_path / "rec.mcap"
    mcap.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 40)
    _fuse_fails(mcap, tmp_path, "rec.mcap", "cannot read bag")
