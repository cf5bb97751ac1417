"""``ipmap validate``: check a dataset (or a map) against its manifest and schema."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ipmap.cache import file_sha256
from ipmap.dataset import schema
from ipmap.errors import InputError
from ipmap.maps.costmap import CostMap


def validate_map(path: Path) -> tuple[list[str], dict]:
    """A map file is checked by the loader every command uses (:meth:`CostMap.load`)."""

    try:
        cm = CostMap.load(path)
    except InputError as exc:
        return [str(exc)], {}
    return [], {"kind": "map", "cells": list(cm.grid.shape), "layers": sorted(cm.layers)}


def _check_array(
    problems: list, where: str, f, name: str, n: int, dtype_kind: str, tail: tuple = ()
) -> np.ndarray | None:
    if name not in f:
        problems.append(f"{where}: dataset {name!r} missing")
        return None
    if not hasattr(f[name], "dtype"):
        problems.append(f"{where}: {name} is not a dataset")
        return None
    a = f[name][()]
    if a.shape != (n, *tail):
        problems.append(f"{where}: {name} has shape {a.shape}, expected {(n, *tail)}")
        return None
    if a.dtype.kind != dtype_kind:
        problems.append(f"{where}: {name} has dtype {a.dtype}")
        return None
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        problems.append(f"{where}: {name} has non-finite values")
    return a


def _validate_env(root: Path, entry: dict, problems: list) -> None:
    """Check one environment (its entry already passed the manifest schema)."""
    try:
        _validate_env_files(root, entry, problems)
    except (OSError, KeyError, ValueError, TypeError) as exc:
        # h5py raises these for objects of the wrong kind (a group where a dataset belongs)
        problems.append(
            f"{root / entry['env_file']}: unreadable ({schema.short_repr(str(exc), 120)})"
        )


def _validate_env_files(root: Path, entry: dict, problems: list) -> None:
    h5py = schema.h5py_filters()

    from ipmap.dataset.reader import check_env_header, read_base_kind, read_camera
    from ipmap.maps.costmap import CostMap, check_hdf5_links

    n = int(entry["frames"])
    env_path = root / entry["env_file"]
    if not env_path.is_file():
        problems.append(f"{env_path}: environment file missing")
        return
    if file_sha256(env_path) != entry["env_sha256"]:
        problems.append(f"{env_path}: checksum does not match the manifest")
        return
    try:
        f = h5py.File(env_path, "r")
    except OSError as exc:
        problems.append(f"{env_path}: unreadable ({exc})")
        return
    with f:
        w = str(env_path)
        try:
            check_env_header(f, entry, w)
            cam = read_camera(f, w)
            H, W = cam.height, cam.width
        except InputError as exc:
            problems.append(str(exc))
            return
        if entry["image_size"] != [H, W]:
            problems.append(
                f"{w}: camera is {H}x{W}, manifest image_size "
                f"{entry['image_size'][0]}x{entry['image_size'][1]}"
            )
        try:
            read_base_kind(f, w)
        except InputError as exc:
            problems.append(str(exc))
        fr = f.get("frames", {})
        shard_of = _check_array(problems, f"{w}:frames", fr, "shard", n, "i")
        row_of = _check_array(problems, f"{w}:frames", fr, "row", n, "i")
        T_cam = _check_array(problems, f"{w}:frames", fr, "T_world_cam", n, "f", (4, 4))
        _check_array(problems, f"{w}:frames", fr, "T_world_base", n, "f", (4, 4))
        sm = f.get("samples", {})
        sf = sm.get("start_frame") if hasattr(sm, "get") else None
        m = len(sf) if sf is not None and hasattr(sf, "shape") and sf.shape else 0
        start = _check_array(problems, f"{w}:samples", sm, "start_frame", m, "i")
        goal_frame = _check_array(problems, f"{w}:samples", sm, "goal_frame", m, "i")
        _check_array(problems, f"{w}:samples", sm, "goal_start", m, "f", (3,))
        _check_array(problems, f"{w}:samples", sm, "goal_world", m, "f", (3,))
        split = _check_array(problems, f"{w}:samples", sm, "split", m, "i")
        if start is not None and len(start) and (start.min() < 0 or start.max() >= n):
            problems.append(f"{w}: sample start frames out of range [0, {n})")
        if (
            goal_frame is not None
            and len(goal_frame)
            and (goal_frame.min() < -1 or goal_frame.max() >= n)
        ):
            problems.append(f"{w}: goal frames out of range (a goal frame is missing)")
        if split is not None:
            for k, code in (("train", 0), ("val", 1)):
                idx = f["split"][k][()] if "split" in f and k in f["split"] else None
                if idx is None:
                    problems.append(f"{w}: split/{k} missing")
                elif not np.array_equal(idx, np.flatnonzero(split == code)):
                    problems.append(f"{w}: split/{k} disagrees with samples/split")
                elif entry["samples"].get(k) != len(idx):
                    problems.append(
                        f"{w}: {len(idx)} {k} samples, manifest says {entry['samples'].get(k)}"
                    )
        if "map" not in f:
            problems.append(f"{w}: map missing")
        else:
            try:
                CostMap.read_h5(f["map"], f"{w}:map")
            except InputError as exc:
                problems.append(str(exc))
    expected_first = 0
    listed = set()
    for s_idx, sh in enumerate(entry["shards"]):
        path = root / sh["file"]
        listed.add(path.name)
        if not path.is_file():
            problems.append(f"{path}: shard missing")
            continue
        if path.stat().st_size != sh.get("bytes"):
            problems.append(
                f"{path}: {path.stat().st_size} bytes, manifest says "
                f"{sh.get('bytes')} (truncated or replaced)"
            )
            continue
        if file_sha256(path) != sh.get("sha256"):
            problems.append(f"{path}: checksum does not match the manifest")
            continue
        first, k = sh["first_frame"], sh["frames"]
        if first != expected_first:
            problems.append(f"{path}: starts at frame {first}, expected {expected_first}")
        expected_first = first + k
        try:
            with h5py.File(path, "r") as g:
                try:
                    check_hdf5_links(g, str(path))
                except InputError as exc:
                    problems.append(str(exc))
                    continue
                d = g.get("depth")
                if d is None or d.dtype != np.uint16 or d.shape != (k, H, W):
                    got = None if d is None else (d.dtype, d.shape)
                    problems.append(f"{path}: depth should be uint16 {(k, H, W)}, is {got}")
                idx = _check_array(problems, str(path), g, "frame_index", k, "i")
                if idx is not None and not np.array_equal(idx, np.arange(first, first + k)):
                    problems.append(f"{path}: frame_index is not {first}..{first + k - 1}")
                Tc = _check_array(problems, str(path), g, "T_world_cam", k, "f", (4, 4))
                if (
                    Tc is not None
                    and T_cam is not None
                    and not np.array_equal(Tc, T_cam[first : first + k])
                ):
                    problems.append(f"{path}: poses differ from the environment index")
                if (
                    shard_of is not None
                    and row_of is not None
                    and not (
                        np.all(shard_of[first : first + k] == s_idx)
                        and np.array_equal(row_of[first : first + k], np.arange(k))
                    )
                ):
                    problems.append(f"{path}: frame index does not point into this shard")
        except OSError as exc:
            problems.append(f"{path}: unreadable ({exc})")
    if expected_first != n:
        problems.append(
            f"{env_path.parent}: shards hold {expected_first} frames, manifest says {n}"
        )
    for p in sorted(env_path.parent.iterdir()):
        if p.name != schema.ENV_FILE and p.name not in listed:
            problems.append(f"{p}: not listed in the manifest (left by an interrupted export?)")


def validate_dataset(root: Path) -> tuple[list[str], dict]:
    root = Path(root)
    try:
        data, path = schema.parse_manifest(root)
    except InputError as exc:
        return [str(exc)], {}
    stale = [
        f"{p}: an unfinished manifest write (left by an interrupted export?)"
        for p in schema.stale_manifest_temps(root)
    ]
    problems = schema.manifest_problems(root, data, path, totals=False)
    if problems:  # the files cannot be checked against a broken manifest
        return problems + stale, {}
    problems = stale
    assert isinstance(data, dict)  # manifest_problems found no fault in its structure
    manifest = data
    names = []
    for entry in manifest["environments"]:
        _validate_env(root, entry, problems)
        names.append(entry["name"])
    envs_dir = root / schema.ENVS
    if envs_dir.is_dir():
        for p in sorted(envs_dir.iterdir()):
            if p.name not in names:
                problems.append(
                    f"{p}: not an environment of the manifest (left by an interrupted export?)"
                )
    totals = manifest.get("totals", {})
    frames = sum(e["frames"] for e in manifest["environments"])
    if not isinstance(totals, dict) or totals.get("frames") != frames:
        said = totals.get("frames") if isinstance(totals, dict) else totals
        problems.append(
            f"{root / schema.MANIFEST}: totals say {schema.short_repr(said)} "
            f"frames, environments {frames}"
        )
    return problems, {"kind": "dataset", "environments": names, "frames": frames}


def validate(path: Path) -> tuple[list[str], dict]:
    """(problems, summary) for a dataset directory or a map (directory or map.h5)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if (path / schema.MANIFEST).is_file():
        return validate_dataset(path)
    if (path / "map.h5").is_file() or path.suffix == ".h5":
        return validate_map(path)
    raise InputError(f"{path}: neither an ipmap dataset (manifest.json) nor a map (map.h5)")


__all__ = ["validate", "validate_dataset", "validate_map"]
