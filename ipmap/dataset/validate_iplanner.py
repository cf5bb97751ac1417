"""``ipmap validate`` on iPlanner TrainingData: a root (``training_list.txt`` and one folder per
environment) or one environment folder.

What iPlanner's trainer reads, and so what is checked, per environment:

* ``depth/<i>.png``: sorted by the integer ``i`` and paired, in that order, with the lines of
  ``odom_ground_truth.txt``; so the names must be 0 .. N-1 and there must be as many images as
  poses. Images must be single-channel 16-bit millimetres, all of one size.
* ``odom_ground_truth.txt``: one ``[x, y, z, qx, qy, qz, qw]`` line per image; the trainer cuts
  each line's first and last two characters (``[`` and ``]\\n``), so every line, the last too,
  must end ``]`` and a newline.
* ``camera_extrinsic.txt`` ``[qx, qy, qz, qw, x, y, z]``; ``depth_intrinsic.txt`` (12 or 16
  numbers).
* ``maps/data/<name>_map.txt`` and ``<name>_ground.txt`` (same shape, finite),
  ``maps/cloud/<name>_cloud.txt`` (x y z rows), ``maps/params/<name>_param.txt`` (4 numbers:
  resolution, origin x, origin y, clearance).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ipmap.errors import FormatError, IpmapError
from ipmap.formats.iplanner_text import parse_number_line, read_single_line
from ipmap.geometry.transforms import quat_is_unit

TRAINING_LIST = "training_list.txt"
#: Depth images decoded per environment (evenly spaced, the first and last included); every
#: file's presence and name is checked, but decoding thousands of PNGs would make validation
#: as slow as a training epoch.
DEPTH_SAMPLES = 16
_INDEX_PNG = re.compile(r"^(\d+)\.png$")


def is_environment(path: Path) -> bool:
    """An iPlanner environment folder (recording part present)."""
    return (path / "depth").is_dir() and (path / "odom_ground_truth.txt").is_file()


def is_training_root(path: Path) -> bool:
    return (path / TRAINING_LIST).is_file() or any(is_environment(p) for p in _subfolders(path))


def looks_like_iplanner(path: Path) -> bool:
    path = Path(path)
    return path.is_dir() and (is_environment(path) or is_training_root(path))


def _subfolders(path: Path) -> list[Path]:
    try:
        return sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
    except OSError:
        return []


def _check_odometry(env: Path, problems: list[str]) -> int | None:
    path = env / "odom_ground_truth.txt"
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        problems.append(f"{path}: unreadable ({exc})")
        return None
    lines = text.splitlines(keepends=True)
    rows, bad = [], False
    for no, line in enumerate(lines, start=1):
        if not line.strip():
            problems.append(f"{path}:{no}: empty line (the trainer reads every line as a pose)")
            bad = True
            break
        try:
            rows.append(parse_number_line(line, path, no, (7,)))
        except IpmapError as exc:
            problems.append(str(exc))
            bad = True
            break
        if not (line.startswith("[") and line.endswith("]\n")):
            problems.append(
                f"{path}:{no}: must be '[x, y, z, qx, qy, qz, qw]' followed by a "
                f"newline (the trainer strips the first character and the last two)"
            )
            bad = True
            break
    if bad:
        return None
    if not rows:
        problems.append(f"{path}: no poses")
        return None
    q = np.stack(rows)[:, 3:7]
    off = np.flatnonzero(~quat_is_unit(q))
    if len(off):
        problems.append(f"{path}:{off[0] + 1}: quaternion is not unit length")
    return len(rows)


def _check_depth(env: Path, n_poses: int | None, problems: list[str]) -> dict:
    from ipmap.formats.depth_image import decode_bytes

    folder = env / "depth"
    names = sorted(p.name for p in folder.iterdir() if p.suffix.lower() == ".png")
    indices = []
    for name in names:
        m = _INDEX_PNG.match(name)
        if m is None:
            problems.append(
                f"{folder / name}: not named <integer>.png (the trainer sorts the "
                f"images by that number)"
            )
            return {}
        indices.append(int(m.group(1)))
    indices.sort()
    if not indices:
        problems.append(f"{folder}: no depth images")
        return {}
    if indices != list(range(len(indices))):
        missing = sorted(set(range(indices[-1] + 1)) - set(indices))
        problems.append(
            f"{folder}: images must be 0.png .. {len(indices) - 1}.png; "
            + (f"{missing[0]}.png is missing" if missing else f"{indices[0]}.png is the first")
        )
    if n_poses is not None and n_poses != len(indices):
        problems.append(
            f"{env}: {len(indices)} depth images but {n_poses} poses in "
            f"odom_ground_truth.txt (the trainer pairs them in order)"
        )
    picks = np.unique(
        np.linspace(0, len(indices) - 1, min(DEPTH_SAMPLES, len(indices))).round().astype(int)
    )
    size = None
    for k in picks:
        path = folder / f"{indices[k]}.png"
        try:
            img = decode_bytes(path.read_bytes())
        except OSError as exc:
            problems.append(f"{path}: cannot read ({exc.strerror or exc})")
            continue
        except FormatError as exc:
            problems.append(f"{path}: {exc}")
            continue
        if img is None:
            problems.append(f"{path}: not a readable image")
            continue
        if img.ndim != 2 or img.dtype != np.uint16:
            problems.append(
                f"{path}: {img.dtype} with {1 if img.ndim == 2 else img.shape[2]} "
                f"channel(s); iPlanner's depth is single-channel uint16 mm"
            )
            continue
        if size is None:
            size = img.shape
        elif img.shape != size:
            problems.append(
                f"{path}: {img.shape[1]}x{img.shape[0]}, but {indices[picks[0]]}.png "
                f"is {size[1]}x{size[0]}"
            )
    out: dict[str, int | str] = {"frames": len(indices), "depth_images_decoded": len(picks)}
    if size is not None:
        out["image_size"] = f"{size[1]}x{size[0]}"
    return out


def _check_single(path: Path, counts: tuple[int, ...], problems: list[str]) -> np.ndarray | None:
    try:
        return read_single_line(path, counts)
    except IpmapError as exc:
        problems.append(str(exc))
        return None


def _load_table(path: Path, problems: list[str]) -> np.ndarray | None:
    if not path.is_file():
        problems.append(f"{path}: missing")
        return None
    try:
        a = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as exc:
        problems.append(f"{path}: not a table of numbers ({exc})")
        return None
    if a.size == 0:
        problems.append(f"{path}: empty")
        return None
    if not np.isfinite(a).all():
        problems.append(f"{path}: non-finite values")
    return a


def _check_maps(env: Path, problems: list[str]) -> list[str]:
    data = env / "maps" / "data"
    if not (env / "maps").is_dir():
        problems.append(
            f"{env}: no maps/ folder: this is an iPlanner CollectedData recording, "
            f"not TrainingData (ipmap build-cost-map {env} -o MAP --iplanner-out "
            f"DIR writes one)"
        )
        return []
    names = (
        sorted(p.name[: -len("_map.txt")] for p in data.glob("*_map.txt")) if data.is_dir() else []
    )
    if not names:
        problems.append(f"{data}: no <name>_map.txt cost map")
        return []
    for name in names:
        cost = _load_table(data / f"{name}_map.txt", problems)
        ground = _load_table(data / f"{name}_ground.txt", problems)
        if cost is not None and ground is not None and cost.shape != ground.shape:
            problems.append(
                f"{data / (name + '_ground.txt')}: shape {ground.shape}, but the "
                f"cost map is {cost.shape}"
            )
        cloud = _load_table(env / "maps" / "cloud" / f"{name}_cloud.txt", problems)
        if cloud is not None and cloud.shape[1] != 3:
            problems.append(
                f"{env / 'maps' / 'cloud' / (name + '_cloud.txt')}: "
                f"{cloud.shape[1]} columns, expected x y z"
            )
        params_path = env / "maps" / "params" / f"{name}_param.txt"
        if not params_path.is_file():
            problems.append(f"{params_path}: missing")
            continue
        params = _load_table(params_path, problems)
        if params is None:
            continue
        params = params.ravel()
        if len(params) != 4:
            problems.append(
                f"{params_path}: {len(params)} numbers, expected 4 (resolution, "
                f"origin x, origin y, clearance)"
            )
        elif not params[0] > 0:
            problems.append(f"{params_path}: resolution {params[0]} is not positive")
    return names


def validate_environment(env: Path) -> tuple[list[str], dict]:
    """(problems, summary) of one iPlanner TrainingData environment folder."""
    env = Path(env)
    problems: list[str] = []
    for need in ("depth", "odom_ground_truth.txt", "camera_extrinsic.txt", "depth_intrinsic.txt"):
        if not (env / need).exists():
            problems.append(f"{env / need}: missing")
    n_poses = _check_odometry(env, problems) if (env / "odom_ground_truth.txt").is_file() else None
    summary: dict = {"kind": "iPlanner TrainingData environment"}
    if (env / "depth").is_dir():
        summary.update(_check_depth(env, n_poses, problems))
    if (env / "camera_extrinsic.txt").is_file():
        ext = _check_single(env / "camera_extrinsic.txt", (7,), problems)
        if ext is not None and not quat_is_unit(ext[:4]):
            problems.append(f"{env / 'camera_extrinsic.txt'}: quaternion is not unit length")
    if (env / "depth_intrinsic.txt").is_file():
        k = _check_single(env / "depth_intrinsic.txt", (9, 12, 16), problems)
        if k is not None and not (k[0] > 0 and k[5 if len(k) != 9 else 4] > 0):
            problems.append(f"{env / 'depth_intrinsic.txt'}: focal lengths must be positive")
    summary["maps"] = _check_maps(env, problems)
    return problems, summary


def validate_iplanner(path: Path) -> tuple[list[str], dict]:
    """(problems, summary) of an iPlanner TrainingData root or environment folder."""
    path = Path(path)
    if is_environment(path):
        return validate_environment(path)
    problems: list[str] = []
    listing = path / TRAINING_LIST
    if listing.is_file():
        names = [ln.strip() for ln in listing.read_text().splitlines() if ln.strip()]
        if not names:
            problems.append(f"{listing}: lists no environment")
    else:
        names = [p.name for p in _subfolders(path) if is_environment(p)]
        problems.append(
            f"{listing}: missing (iPlanner's trainer reads the environment names "
            f"from it; folders found: {', '.join(names)})"
        )
    envs = {}
    for name in names:
        env = path / name
        if not env.is_dir():
            problems.append(f"{listing}: lists {name!r}, but {env} does not exist")
            continue
        p, s = validate_environment(env)
        problems += p
        envs[name] = {k: v for k, v in s.items() if k != "kind"}
    return problems, {"kind": "iPlanner TrainingData folder", "environments": envs}


__all__ = ["looks_like_iplanner", "validate_environment", "validate_iplanner"]
