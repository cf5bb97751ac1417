"""Reading datasets: samples as (depth in metres, goal, start pose, environment), no torch.

Safe with multiple DataLoader workers: the small index arrays are read once when the reader
is made, and HDF5 files are opened lazily in each process (handles never cross a fork).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ipmap.camera import Camera
from ipmap.dataset import schema
from ipmap.dataset.split import TRAIN, VAL
from ipmap.errors import ConfigError, InputError


@dataclass
class Sample:
    depth_m: np.ndarray
    """(H, W) float32 depth in metres; invalid or beyond ``max_depth_m`` set to
    ``invalid_value`` (0 by default, as iPlanner feeds its network)."""
    goal: np.ndarray
    """(3,) goal position in the start's planning frame (x forward, y left, z up)."""
    T_world_base: np.ndarray
    """(4, 4) the start's planning frame in the world (robot base, or camera heading)."""
    T_world_cam: np.ndarray
    """(4, 4) the start's camera pose."""
    env_id: int
    env: str
    frame: int
    goal_frame: int
    """Frame whose position is the goal, -1 for goals sampled on the map."""
    goal_world: np.ndarray


@dataclass
class Environment:
    name: str
    camera: Camera
    frames: int
    shards: list[str]
    frame_shard: np.ndarray
    frame_row: np.ndarray
    T_world_cam: np.ndarray
    T_world_base: np.ndarray
    start_frame: np.ndarray
    goal_frame: np.ndarray
    goal_start: np.ndarray
    goal_world: np.ndarray
    sample_split: np.ndarray
    base_kind: str
    env_file: Path


def load_environment(root: Path, entry: dict) -> Environment:
    import h5py

    path = root / entry["env_file"]
    try:
        with h5py.File(path, "r") as f:
            c = f["camera"].attrs
            camera = Camera(int(c["width"]), int(c["height"]), float(c["fx"]), float(c["fy"]),
                            float(c["cx"]), float(c["cy"]), float(c["depth_scale_m"]))
            fr, sm = f["frames"], f["samples"]
            return Environment(
                name=entry["name"], camera=camera, frames=int(entry["frames"]),
                shards=[str(root / s["file"]) for s in entry["shards"]],
                frame_shard=fr["shard"][()], frame_row=fr["row"][()],
                T_world_cam=fr["T_world_cam"][()], T_world_base=fr["T_world_base"][()],
                start_frame=sm["start_frame"][()], goal_frame=sm["goal_frame"][()],
                goal_start=sm["goal_start"][()], goal_world=sm["goal_world"][()],
                sample_split=sm["split"][()], base_kind=str(f.attrs["base_kind"]),
                env_file=path,
            )
    except (OSError, KeyError) as exc:
        raise InputError(f"{path}: unreadable environment file ({exc})") from None


class DatasetReader:
    """Random access to the samples of a dataset (optionally one split, some environments)."""

    def __init__(self, path: Path | str, split: str | None = "train",
                 environments: list[str] | None = None, max_depth_m: float = 10.0,
                 invalid_value: float = 0.0):
        if split not in ("train", "val", None):
            raise ConfigError(f"split must be 'train', 'val' or None, got {split!r}")
        self.root = Path(path)
        self.manifest = schema.read_manifest(self.root)
        entries = self.manifest["environments"]
        if environments is not None:
            known = {e["name"] for e in entries}
            missing = [n for n in environments if n not in known]
            if missing:
                raise ConfigError(f"{self.root}: no environment {missing[0]!r} (have: "
                                  f"{', '.join(sorted(known))})")
            entries = [e for e in entries if e["name"] in environments]
        self.envs = [load_environment(self.root, e) for e in entries]
        self.split = split
        self.max_depth_m = max_depth_m
        self.invalid_value = invalid_value
        want = {"train": (TRAIN,), "val": (VAL,), None: (TRAIN, VAL)}[split]
        ids, rows = [], []
        for k, env in enumerate(self.envs):
            r = np.flatnonzero(np.isin(env.sample_split, want))
            ids.append(np.full(len(r), k, np.int32))
            rows.append(r)
        self.sample_env = np.concatenate(ids) if ids else np.zeros(0, np.int32)
        self.sample_row = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        self._handles: dict = {}
        self._pid = os.getpid()
        self._maps: dict = {}

    def __len__(self) -> int:
        return len(self.sample_row)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_handles"] = {}
        return state

    def _shard(self, env_id: int, shard: int):
        h5py = schema.h5py_filters()

        if os.getpid() != self._pid:  # forked into a worker: never reuse the parent's handles
            self._handles, self._pid = {}, os.getpid()
        key = (env_id, shard)
        h = self._handles.get(key)
        if h is None:
            path = self.envs[env_id].shards[shard]
            try:
                h = self._handles[key] = h5py.File(path, "r")
            except OSError as exc:
                raise InputError(f"{path}: cannot open shard ({exc})") from None
        return h

    def depth_mm(self, env_id: int, frame: int) -> np.ndarray:
        """The stored uint16 millimetre image of a frame."""
        env = self.envs[env_id]
        return self._shard(env_id, int(env.frame_shard[frame]))["depth"][int(env.frame_row[frame])]

    def depth_m(self, env_id: int, frame: int) -> np.ndarray:
        mm = self.depth_mm(env_id, frame)
        z = mm.astype(np.float32) * np.float32(schema.DEPTH_SCALE_M)
        bad = (mm == 0) | (z > self.max_depth_m)
        z[bad] = self.invalid_value
        return z

    def locate(self, i: int) -> tuple[int, int, int]:
        """(environment id, sample row in it, start frame) of sample ``i``, without reading
        any image."""
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        k = int(self.sample_env[i])
        r = int(self.sample_row[i])
        return k, r, int(self.envs[k].start_frame[r])

    def __getitem__(self, i: int) -> Sample:
        k, r, f = self.locate(i)
        env = self.envs[k]
        return Sample(
            depth_m=self.depth_m(k, f), goal=env.goal_start[r].astype(np.float32),
            T_world_base=env.T_world_base[f], T_world_cam=env.T_world_cam[f], env_id=k,
            env=env.name, frame=f, goal_frame=int(env.goal_frame[r]),
            goal_world=env.goal_world[r],
        )

    def cost_map(self, env_id: int):
        """The environment's cost map (loaded once per process)."""
        import h5py

        from ipmap.costmap import CostMap

        if env_id not in self._maps:
            path = self.envs[env_id].env_file
            with h5py.File(path, "r") as f:
                self._maps[env_id] = CostMap.read_h5(f["map"], f"{path}:map")
        return self._maps[env_id]

    def close(self) -> None:
        for h in self._handles.values():
            h.close()
        self._handles = {}


__all__ = ["DatasetReader", "Environment", "Sample", "load_environment"]
