"""The torch Dataset adapter over :class:`ipmap.dataset.DatasetReader`."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ipmap.dataset import DatasetReader


class PlannerDataset(Dataset):
    """Samples as tensors: depth (1, H, W) metres (0 = no return), goal (3,), T_world_base and
    T_world_cam (4, 4), env_id, index. Depth is resized to ``image_size`` (nearest)."""

    def __init__(self, root, split: str | None = "train", image_size: tuple[int, int] | None
                 = None, max_depth_m: float = 10.0):
        self.reader = DatasetReader(root, split=split, max_depth_m=max_depth_m)
        self.image_size = image_size

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> dict:
        s = self.reader[i]
        depth = s.depth_m
        if self.image_size is not None and depth.shape != tuple(self.image_size):
            h, w = self.image_size
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        return {
            "depth": torch.from_numpy(np.ascontiguousarray(depth))[None],
            "goal": torch.from_numpy(s.goal.astype(np.float32)),
            "T_world_base": torch.from_numpy(s.T_world_base.astype(np.float32)),
            "T_world_cam": torch.from_numpy(s.T_world_cam.astype(np.float32)),
            "env_id": torch.tensor(s.env_id, dtype=torch.long),
            "index": torch.tensor(i, dtype=torch.long),
        }


__all__ = ["PlannerDataset"]
