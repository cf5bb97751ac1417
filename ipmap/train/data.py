"""The torch Dataset adapter over :class:`ipmap.dataset.DatasetReader`."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ipmap.dataset import DatasetReader
from ipmap.geometry.camera import Camera
from ipmap.train.bev import BevGrid, bev_image


class PlannerDataset(Dataset):
    """Samples as tensors: depth (1, H, W) metres (0 = no return), goal (3,), T_world_base and
    T_world_cam (4, 4), env_id, index; goal_angle (1, H, W) with ``goal_channel``, and the
    bird's-eye view bev (C, H', W') with ``bev``. Depth is resized to ``image_size``
    (nearest) first."""

    def __init__(
        self,
        root,
        split: str | None = "train",
        image_size: tuple[int, int] | None = None,
        max_depth_m: float = 10.0,
        goal_channel: bool = False,
        bev: BevGrid | None = None,
    ):
        self.reader = DatasetReader(root, split=split, max_depth_m=max_depth_m)
        self.image_size = image_size
        self.goal_channel = goal_channel
        self.bev = bev
        self._rays: dict[int, np.ndarray] = {}
        self._cameras: dict[tuple[int, tuple[int, ...]], Camera] = {}

    def camera(self, env_id: int, shape: tuple[int, int]) -> Camera:
        """Environment ``env_id``'s camera resampled to the (H, W) ``shape``."""
        key = (env_id, tuple(shape))
        if key not in self._cameras:
            self._cameras[key] = self.reader.envs[env_id].camera.with_size(shape[1], shape[0])
        return self._cameras[key]

    def _camera_rays(self, env_id: int, shape: tuple[int, int]) -> np.ndarray:
        """(H, W, 3) unit rays of the network input's pixels in the camera frame."""
        if env_id not in self._rays:
            rx, ry = self.camera(env_id, shape).ray_grid()
            rays = np.dstack([rx, ry, np.ones_like(rx)])
            self._rays[env_id] = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        return self._rays[env_id]

    def goal_angle(
        self, env_id: int, shape: tuple[int, int], goal: np.ndarray, T_base_cam: np.ndarray
    ) -> np.ndarray:
        """(H, W) horizontal angle from the goal's direction to each pixel's ray, radians
        in (-pi, pi], both in the planning frame (x forward, y left)."""
        rays = self._camera_rays(env_id, shape) @ T_base_cam[:3, :3].T
        angle = np.arctan2(rays[..., 1], rays[..., 0]) - np.arctan2(goal[1], goal[0])
        return np.angle(np.exp(1j * angle)).astype(np.float32)

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> dict:
        s = self.reader[i]
        depth = s.depth_m
        if self.image_size is not None and depth.shape != tuple(self.image_size):
            h, w = self.image_size
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        out = {}
        if self.goal_channel or self.bev is not None:
            T_base_cam = np.linalg.inv(s.T_world_base) @ s.T_world_cam
        if self.goal_channel:
            out["goal_angle"] = torch.from_numpy(
                self.goal_angle(s.env_id, depth.shape, s.goal, T_base_cam)
            )[None]
        if self.bev is not None:
            out["bev"] = torch.from_numpy(
                bev_image(self.bev, depth, self.camera(s.env_id, depth.shape), T_base_cam, s.goal)
            )
        return out | {
            "depth": torch.from_numpy(np.ascontiguousarray(depth))[None],
            "goal": torch.from_numpy(s.goal.astype(np.float32)),
            "T_world_base": torch.from_numpy(s.T_world_base.astype(np.float32)),
            "T_world_cam": torch.from_numpy(s.T_world_cam.astype(np.float32)),
            "env_id": torch.tensor(s.env_id, dtype=torch.long),
            "index": torch.tensor(i, dtype=torch.long),
        }


__all__ = ["PlannerDataset"]
