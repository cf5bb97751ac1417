"""PlannerNet: a ResNet-18-style depth encoder, a goal embedding, and heads for the path's key
points and its collision probability (iPlanner, section III)."""

from __future__ import annotations

import torch
from torch import nn


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class DepthEncoder(nn.Module):
    """ResNet-18 layout (stem, 4 stages of 2 basic blocks) on a 1-channel depth image."""

    def __init__(self, width: int = 64, in_channels: int = 1):
        super().__init__()
        w = width
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, w, 7, 2, 3, bias=False),
            nn.BatchNorm2d(w),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        )
        stages, cin = [], w
        for k, stride in enumerate((1, 2, 2, 2)):
            cout = w * 2**k
            stages += [BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)]
            cin = cout
        self.stages = nn.Sequential(*stages)
        self.out_channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))


class BevEncoder(nn.Module):
    """A small residual CNN over the bird's-eye grid (stem at full resolution, then stages
    at 1/2 and 1/4): the grid is already in the path's coordinates, so shallow is enough."""

    def __init__(self, width: int = 32, in_channels: int = 15):
        super().__init__()
        w = width
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, w, 3, 1, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)
        )
        self.stages = nn.Sequential(
            BasicBlock(w, w, 1),
            BasicBlock(w, 2 * w, 2),
            BasicBlock(2 * w, 2 * w, 1),
            BasicBlock(2 * w, 4 * w, 2),
            BasicBlock(4 * w, 4 * w, 1),
        )
        self.out_channels = 4 * w

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))


class PlannerNet(nn.Module):
    """(depth (B, 1, H, W) in metres, goal (B, 3)[, goal angle][, bev]) -> (key points
    (B, n, 3), fear (B,)). With ``bev_shape`` (channels, H, W) the network reads the
    bird's-eye grid instead of the depth image."""

    def __init__(
        self,
        n_keypoints: int = 5,
        width: int = 64,
        max_depth_m: float = 10.0,
        straight_prior: bool = True,
        image_size: tuple[int, int] = (360, 640),
        goal_channel: bool = False,
        bev_shape: tuple[int, int, int] | None = None,
    ):
        super().__init__()
        self.n = n_keypoints
        self.max_depth_m = max_depth_m
        self.straight_prior = straight_prior
        self.goal_channel = goal_channel
        self.bev = bev_shape is not None
        self.encoder: BevEncoder | DepthEncoder
        if bev_shape is not None:
            self.encoder = BevEncoder(width, bev_shape[0])
            probe = torch.zeros(1, *bev_shape)
        else:
            self.encoder = DepthEncoder(width, 2 if goal_channel else 1)
            probe = torch.zeros(1, 2 if goal_channel else 1, *image_size)
        c = self.encoder.out_channels
        g = max(16, c // 8)
        self.goal_embed = nn.Sequential(nn.Linear(3, g), nn.ReLU(inplace=True))
        # Flattened, not pooled: where an obstacle is in the image decides where to go.
        with torch.no_grad():
            fh, fw = self.encoder(probe).shape[2:]
        k = 64
        self.fuse = nn.Sequential(
            nn.Conv2d(c + g, c // 2, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c // 2, k, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Flatten(),
        )
        self.mlp = nn.Sequential(nn.Linear(k * fh * fw, 256), nn.ReLU(inplace=True))
        self.keypoint_head = nn.Linear(256, 3 * n_keypoints)
        self.fear_head = nn.Linear(256, 1)
        if straight_prior:  # start as the straight line to the goal
            nn.init.zeros_(self.keypoint_head.weight)
            nn.init.zeros_(self.keypoint_head.bias)

    def forward(
        self,
        depth: torch.Tensor,
        goal: torch.Tensor,
        goal_angle: torch.Tensor | None = None,
        bev: torch.Tensor | None = None,
    ):
        """``goal_angle`` (B, 1, H, W), radians: required with ``goal_channel``; ``bev``
        (B, C, H', W'): required with ``bev_shape``."""
        if self.bev:
            x = bev
        else:
            x = depth / self.max_depth_m
            if self.goal_channel:
                assert goal_angle is not None, "a goal-channel network needs goal_angle"
                x = torch.cat([x, goal_angle / torch.pi], dim=1)
        f = self.encoder(x)
        e = self.goal_embed(goal)[:, :, None, None].expand(-1, -1, f.shape[2], f.shape[3])
        h = self.mlp(self.fuse(torch.cat([f, e], dim=1)))
        kp = self.keypoint_head(h).view(-1, self.n, 3)
        if self.straight_prior:
            frac = torch.arange(1, self.n + 1, device=goal.device, dtype=goal.dtype) / self.n
            kp = kp + frac[None, :, None] * goal[:, None, :]
        fear = torch.sigmoid(self.fear_head(h)).squeeze(1)
        return kp, fear


__all__ = ["BevEncoder", "DepthEncoder", "PlannerNet"]
