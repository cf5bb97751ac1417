"""The optional torch part: an iPlanner-style planner trained by imperative learning on ipmap
datasets (``pip install ipmap[train]``). Nothing outside this package imports torch."""

from __future__ import annotations

from ipmap.errors import ConfigError


def require_torch():
    """torch, or a one-line error saying how to install it."""
    try:
        import torch
    except ImportError:
        raise ConfigError(
            "training needs torch: pip install 'ipmap[train]' (on CPU-only "
            "machines install torch==2.13.0 first, the CPU build)"
        ) from None
    return torch


__all__ = ["require_torch"]
