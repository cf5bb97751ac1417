"""Reading datasets: samples as (depth in metres, goal, start pose, environment), no torch.

Safe with multiple DataLoader workers: the small index arrays are read once when the reader
is made, and HDF5 files are opened lazily in each process (handles never cross a fork).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ipmap.dataset import schema
from ipmap.dataset.split import TRAIN, VAL
from ipmap.errors import ConfigError, InputError
from ipmap.geometry.camera import Camera
from ipmap.maps.costmap import CostMap, check_hdf5_links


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


BASE_KINDS = ("base", "camera_heading")


def read_camera(f, where: str) -> Camera:
    """The stored images' camera of an open ``env.h5`` (InputError naming the field)."""
    if "camera" not in f:
        raise InputError(f"{where}: camera group missing")
    c = f["camera"].attrs
    values: dict[str, Any] = {}
    for key, kind in (
        ("width", int),
        ("height", int),
        ("fx", float),
        ("fy", float),
        ("cx", float),
        ("cy", float),
        ("depth_scale_m", float),
    ):
        v = c.get(key)
        arr = np.asarray(v) if v is not None else None
        if (
            arr is None
            or arr.shape != ()
            or arr.dtype.kind not in ("iuf" if kind is float else "iu")
        ):
            raise InputError(
                f"{where}: camera/{key} missing or not a number ({schema.short_repr(v)})"
            )
        values[key] = kind(arr)
    try:
        cam = Camera(**values)
    except ConfigError as exc:
        raise InputError(f"{where}: camera: {exc}") from None
    if "K" in f["camera"]:  # written for other tools; it must say what the attributes say
        K = f["camera"]["K"]
        if (
            not hasattr(K, "shape")
            or K.shape != (3, 3)
            or K.dtype.kind not in "iuf"
            or not np.allclose(K[()], cam.K, rtol=1e-6, atol=1e-9)
        ):
            raise InputError(
                f"{where}: camera/K disagrees with the camera attributes fx, fy, cx, cy"
            )
    return cam


def _text_attr(f, name: str):
    v = f.attrs.get(name)
    return v.decode(errors="replace") if isinstance(v, bytes) else v


def check_env_header(f, entry: dict, where: str) -> None:
    """An open ``env.h5`` belongs to its manifest entry: no HDF5 link leads out of it, and
    its ``environment`` and ``goals`` attributes are the entry's (InputError naming them)."""
    check_hdf5_links(f, where)
    for attr, key in (("environment", "name"), ("goals", "goals")):
        v = _text_attr(f, attr)
        if v != entry.get(key):
            raise InputError(
                f"{where}: {attr} is {schema.short_repr(v)}, the manifest says "
                f"{schema.short_repr(entry.get(key))}"
            )


def read_base_kind(f, where: str) -> str:
    kind = f.attrs.get("base_kind")
    if isinstance(kind, bytes):
        kind = kind.decode(errors="replace")
    if kind not in BASE_KINDS:
        raise InputError(
            f"{where}: base_kind must be one of {', '.join(BASE_KINDS)}, got "
            f"{schema.short_repr(kind)}"
        )
    return kind


def _array(group, name: str, where: str, shape: tuple, kind: str) -> np.ndarray:
    """``group[name]``, which must be a dataset of ``shape`` (-1: any length) and dtype kind."""
    d = group.get(name) if hasattr(group, "get") else None
    if d is None or not hasattr(d, "shape"):
        raise InputError(f"{where}/{name}: missing")
    if len(d.shape) != len(shape) or any(
        w not in (-1, g) for w, g in zip(shape, d.shape, strict=True)
    ):
        raise InputError(
            f"{where}/{name}: shape {d.shape}, expected "
            f"{tuple('N' if w == -1 else w for w in shape)}"
        )
    if d.dtype.kind not in kind:
        raise InputError(
            f"{where}/{name}: dtype {d.dtype} is not {'a float' if kind == 'f' else 'an integer'}"
        )
    a = d[()]
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise InputError(f"{where}/{name}: non-finite values")
    return a


def load_environment(root: Path, entry: dict) -> Environment:
    """One environment of a manifest (whose entry :func:`schema.read_manifest` checked), with
    its index arrays checked against each other."""
    import h5py

    path = root / entry["env_file"]
    w = str(path)
    n = int(entry["frames"])
    try:
        with h5py.File(path, "r") as f:
            check_env_header(f, entry, w)
            camera = read_camera(f, w)
            base_kind = read_base_kind(f, w)
            fr, sm = f.get("frames"), f.get("samples")
            if fr is None or sm is None:
                raise InputError(f"{w}: {'frames' if fr is None else 'samples'} group missing")
            shard = _array(fr, "shard", f"{w}:frames", (n,), "iu")
            row = _array(fr, "row", f"{w}:frames", (n,), "iu")
            start = _array(sm, "start_frame", f"{w}:samples", (-1,), "iu")
            m = len(start)
            goal_frame = _array(sm, "goal_frame", f"{w}:samples", (m,), "iu")
            env = Environment(
                name=entry["name"],
                camera=camera,
                frames=n,
                shards=[str(root / s["file"]) for s in entry["shards"]],
                frame_shard=shard,
                frame_row=row,
                T_world_cam=_array(fr, "T_world_cam", f"{w}:frames", (n, 4, 4), "f"),
                T_world_base=_array(fr, "T_world_base", f"{w}:frames", (n, 4, 4), "f"),
                start_frame=start,
                goal_frame=goal_frame,
                goal_start=_array(sm, "goal_start", f"{w}:samples", (m, 3), "f"),
                goal_world=_array(sm, "goal_world", f"{w}:samples", (m, 3), "f"),
                sample_split=_array(sm, "split", f"{w}:samples", (m,), "iu"),
                base_kind=base_kind,
                env_file=path,
            )
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise InputError(
            f"{path}: unreadable environment file ({schema.short_repr(str(exc))})"
        ) from None
    if m and (
        start.min() < 0 or start.max() >= n or goal_frame.min() < -1 or goal_frame.max() >= n
    ):
        raise InputError(f"{w}: sample frames out of range [0, {n})")
    if n and (shard.min() < 0 or shard.max() >= len(env.shards) or row.min() < 0):
        raise InputError(f"{w}: frames/shard points outside the {len(env.shards)} shards")
    return env


class DatasetReader:
    """Random access to the samples of a dataset (optionally one split, some environments)."""

    def __init__(
        self,
        path: Path | str,
        split: str | None = "train",
        environments: list[str] | None = None,
        max_depth_m: float = 10.0,
        invalid_value: float = 0.0,
    ):
        if split not in ("train", "val", None):
            raise ConfigError(f"split must be 'train', 'val' or None, got {split!r}")
        self.root = Path(path)
        self.manifest = schema.read_manifest(self.root)
        entries = self.manifest["environments"]
        if environments is not None:
            known = {e["name"] for e in entries}
            missing = [n for n in environments if n not in known]
            if missing:
                raise ConfigError(
                    f"{self.root}: no environment {missing[0]!r} (have: {', '.join(sorted(known))})"
                )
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
                h = h5py.File(path, "r")
            except OSError as exc:
                raise InputError(f"{path}: cannot open shard ({exc})") from None
            try:
                check_hdf5_links(h, str(path))
            except InputError:
                h.close()
                raise
            self._handles[key] = h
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
            depth_m=self.depth_m(k, f),
            goal=env.goal_start[r].astype(np.float32),
            T_world_base=env.T_world_base[f],
            T_world_cam=env.T_world_cam[f],
            env_id=k,
            env=env.name,
            frame=f,
            goal_frame=int(env.goal_frame[r]),
            goal_world=env.goal_world[r],
        )

    def cost_map(self, env_id: int):
        """The environment's cost map (loaded once per process)."""
        import h5py

        if env_id not in self._maps:
            path = self.envs[env_id].env_file
            try:
                with h5py.File(path, "r") as f:
                    if "map" not in f:
                        raise InputError(f"{path}: map group missing")
                    self._maps[env_id] = CostMap.read_h5(f["map"], f"{path}:map")
            except OSError as exc:
                raise InputError(f"{path}: unreadable environment file ({exc})") from None
        return self._maps[env_id]

    def close(self) -> None:
        for h in self._handles.values():
            h.close()
        self._handles = {}


__all__ = ["DatasetReader", "Environment", "Sample", "load_environment"]
