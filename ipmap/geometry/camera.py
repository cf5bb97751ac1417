"""Pinhole depth camera and vectorised back-projection."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ipmap.errors import ConfigError


@dataclass(frozen=True)
class Camera:
    """A pinhole depth camera in the optical convention (z forward, x right, y down)."""

    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    fx: float
    """Focal length along x, pixels."""
    fy: float
    """Focal length along y, pixels."""
    cx: float
    """Principal point x, pixels (0 = centre of the first pixel)."""
    cy: float
    """Principal point y, pixels."""
    depth_scale_m: float = 0.001
    """Metres per raw depth unit (0.001 for millimetre PNGs, 0.0002 for TUM, 1 for float)."""
    _rays: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        values = (self.width, self.height, self.fx, self.fy, self.cx, self.cy, self.depth_scale_m)
        if not all(np.isfinite(v) for v in values):
            raise ConfigError(f"camera parameters must be finite, got {self.describe()}")
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ConfigError(
                f"camera needs positive size and focal lengths, got {self.describe()}"
            )
        if self.depth_scale_m <= 0:
            raise ConfigError(f"depth scale must be positive, got {self.depth_scale_m}")

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def describe(self) -> str:
        return (
            f"{self.width}x{self.height} fx={self.fx:g} fy={self.fy:g} "
            f"cx={self.cx:g} cy={self.cy:g} scale={self.depth_scale_m:g} m/unit"
        )

    def with_size(self, width: int, height: int) -> Camera:
        """The same camera resampled to another image size (intrinsics scaled)."""
        sx, sy = width / self.width, height / self.height
        return Camera(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            self.depth_scale_m,
        )

    def ray_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel (x/z, y/z) of the viewing rays, float32 (H, W) each; cached."""
        if "xy" not in self._rays:
            u = (np.arange(self.width, dtype=np.float64) - self.cx) / self.fx
            v = (np.arange(self.height, dtype=np.float64) - self.cy) / self.fy
            rx = np.broadcast_to(u[None, :], (self.height, self.width)).astype(np.float32)
            ry = np.broadcast_to(v[:, None], (self.height, self.width)).astype(np.float32)
            self._rays["xy"] = (rx, ry)
        return self._rays["xy"]

    def depth_to_metres(self, depth: np.ndarray) -> np.ndarray:
        """Raw depth image to float32 metres; invalid pixels (0, NaN, inf) become NaN."""
        if depth.dtype.kind == "f":
            z = depth.astype(np.float32, copy=True)
            if self.depth_scale_m != 1.0:
                z *= np.float32(self.depth_scale_m)
            z[~np.isfinite(z) | (z <= 0)] = np.nan
            return z
        z = depth.astype(np.float32) * np.float32(self.depth_scale_m)
        z[depth == 0] = np.nan
        return z

    def valid_mask(self, depth_m: np.ndarray, min_depth_m: float, max_depth_m: float) -> np.ndarray:
        """Pixels whose metric depth is finite and within [min, max]."""
        with np.errstate(invalid="ignore"):
            return (depth_m >= min_depth_m) & (depth_m <= max_depth_m)

    def backproject(
        self, depth_m: np.ndarray, min_depth_m: float = 0.0, max_depth_m: float = np.inf
    ) -> np.ndarray:
        """Camera-frame points (N, 3) float32 of the valid pixels of a metric depth image.

        Row-major pixel order; invalid pixels (NaN, outside the depth range) are skipped.
        """
        if depth_m.shape != (self.height, self.width):
            raise ConfigError(
                f"depth image is {depth_m.shape[1]}x{depth_m.shape[0]} but the camera is "
                f"{self.width}x{self.height}"
            )
        rx, ry = self.ray_grid()
        mask = self.valid_mask(depth_m, min_depth_m, max_depth_m)
        z = depth_m[mask]
        pts = np.empty((z.size, 3), dtype=np.float32)
        pts[:, 0] = rx[mask] * z
        pts[:, 1] = ry[mask] * z
        pts[:, 2] = z
        return pts

    def backproject_organized(self, depth_m: np.ndarray) -> np.ndarray:
        """Organized (H, W, 3) camera-frame points; NaN where depth is invalid."""
        rx, ry = self.ray_grid()
        return np.stack([rx * depth_m, ry * depth_m, depth_m], axis=-1)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points, keeping float32 when given float32."""
    R = T[:3, :3].astype(pts.dtype)
    t = T[:3, 3].astype(pts.dtype)
    out = pts @ R.T
    out += t
    return out
