from __future__ import annotations

import cv2
import numpy as np
import pytest

from ipmap.geometry.camera import Camera
from tests.support import shared


def test_backprojection_matches_pcl_organized_cloud():
    import open3d as o3d

    base = shared("pcl", "grabber_sequences")
    depth = cv2.imread(
        str(base / "tiff" / "frame_20121214T142255.814212_depth.tiff"), cv2.IMREAD_UNCHANGED
    )
    assert depth.dtype == np.uint16 and depth.shape == (480, 640)
    pcd = o3d.io.read_point_cloud(
        str(base / "pcd" / "frame_20121214T142255.814212.pcd"),
        remove_nan_points=False,
        remove_infinite_points=False,
    )
    oracle = np.asarray(pcd.points).reshape(480, 640, 3)
    cam = Camera(640, 480, 525.0, 525.0, 320.0, 240.0, 0.001)
    ours = cam.backproject_organized(cam.depth_to_metres(depth))
    valid_oracle = np.isfinite(oracle[..., 2])
    valid_ours = np.isfinite(ours[..., 2])
    assert valid_oracle.sum() > 250_000
    np.testing.assert_array_equal(valid_ours, valid_oracle)
    diff = np.abs(ours[valid_ours] - oracle[valid_ours])
    assert diff[:, 2].max() < 1e-6  # z is depth / 1000 exactly
    # The oracle's x/y imply fx ~524-525: a few millimetres at most.
    assert np.percentile(diff[:, :2], 99) < 0.004
    assert diff[:, :2].max() < 0.01


def test_backproject_skips_invalid_and_out_of_range():
    cam = Camera(4, 3, 2.0, 2.0, 1.5, 1.0, 0.001)
    depth = np.array([[0, 100, 1000, 5000], [65535, 2000, 0, 300], [1, 2, 3000, 4000]], np.uint16)
    z = cam.depth_to_metres(depth)
    pts = cam.backproject(z, min_depth_m=0.2, max_depth_m=4.5)
    expected = sorted([1.0, 2.0, 0.3, 3.0, 4.0])
    np.testing.assert_allclose(sorted(pts[:, 2].tolist()), expected, rtol=1e-6)
    # pixel (u=2, v=0) at depth 1 m: x = (2 - 1.5) / 2 = 0.25, y = (0 - 1) / 2 = -0.5
    row = pts[np.isclose(pts[:, 2], 1.0)][0]
    np.testing.assert_allclose(row, [0.25, -0.5, 1.0], atol=1e-6)


def test_float_depth_nan_is_invalid():
    cam = Camera(2, 1, 1.0, 1.0, 0.5, 0.0, 1.0)
    z = cam.depth_to_metres(np.array([[np.nan, 2.0]], np.float32))
    assert np.isnan(z[0, 0]) and z[0, 1] == 2.0


def test_camera_rejects_bad_parameters():
    from ipmap.errors import ConfigError

    with pytest.raises(ConfigError):
        Camera(640, 480, -1.0, 500.0, 320.0, 240.0)
    with pytest.raises(ConfigError):
        Camera(640, 480, float("nan"), 500.0, 320.0, 240.0)
