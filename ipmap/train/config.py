"""Training configuration: :class:`TrainConfig` lives in :mod:`ipmap.config` with the other
configs (it needs no torch); this module keeps the old import path working."""

from __future__ import annotations

from ipmap.config import TrainConfig

__all__ = ["TrainConfig"]
