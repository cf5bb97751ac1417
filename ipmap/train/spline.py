"""A differentiable natural cubic spline through the origin and the key points.

With unit knot spacing the interpolated points are a fixed linear map of the control points,
so the spline is one matrix product (precomputed once), exact at the key points and trivially
differentiable.
"""

from __future__ import annotations

import numpy as np


def spline_basis(n_keypoints: int, points_per_segment: int) -> np.ndarray:
    """(n * m + 1, n + 1) matrix B with path = B @ [origin, k_1, ..., k_n]."""
    n, m = n_keypoints, points_per_segment
    P = np.eye(n + 1)  # control values of each basis function
    M = np.zeros((n + 1, n + 1))  # second derivatives (natural: zero at both ends)
    if n >= 2:
        A = np.diag(np.full(n - 1, 4.0)) + np.diag(np.ones(n - 2), 1) + np.diag(np.ones(n - 2), -1)
        rhs = 6.0 * (P[2:] - 2.0 * P[1:-1] + P[:-2])
        M[1:-1] = np.linalg.solve(A, rhs)
    t = np.linspace(0.0, n, n * m + 1)
    seg = np.minimum(np.floor(t).astype(int), n - 1)
    u = (t - seg)[:, None]
    B = (
        (1 - u) * P[seg]
        + u * P[seg + 1]
        + ((1 - u) ** 3 - (1 - u)) * M[seg] / 6.0
        + (u**3 - u) * M[seg + 1] / 6.0
    )
    return B


class Spline:
    """``Spline(n, m)(keypoints (B, n, 3)) -> path (B, n * m + 1, 3)`` starting at the origin."""

    def __init__(self, n_keypoints: int, points_per_segment: int):
        self.basis = spline_basis(n_keypoints, points_per_segment)
        self._cache: dict = {}

    def __call__(self, keypoints):
        import torch

        key = (keypoints.dtype, keypoints.device)
        if key not in self._cache:
            self._cache[key] = torch.as_tensor(
                self.basis[:, 1:], dtype=keypoints.dtype, device=keypoints.device
            )
        # The origin's column multiplies zeros: only the key points' columns matter.
        return torch.einsum("tk,bkd->btd", self._cache[key], keypoints)


__all__ = ["Spline", "spline_basis"]
