"""ROS bag sources: ROS 1 ``.bag``, ROS 2 sqlite3 (``.db3``) and MCAP, read with ``rosbags``.

Opening a bag makes one pass over the small messages (camera info, TF, poses) and over the
depth messages' headers only; depth images are decoded later, streamed in order, so memory
does not grow with the recording. Image stamps are matched to poses from a pose topic or the
TF tree (interpolated, never extrapolated, within ``sync_tolerance_s``).
"""

from __future__ import annotations

import contextlib
import struct
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ipmap.config import SourceConfig
from ipmap.errors import (
    PASS_INTRINSICS,
    BagError,
    ConfigError,
    DataError,
    IpmapError,
    setting,
)
from ipmap.formats.iplanner_text import read_single_line
from ipmap.frames import Sequence
from ipmap.geometry.camera import Camera
from ipmap.geometry.transforms import (
    invert,
    matrix_to_translation_quat,
    pose_matrix,
    quat_is_unit,
    rotation_error,
)
from ipmap.registry import SOURCE_KINDS
from ipmap.sources.ros_depth import DepthLayout, decode_depth, depth_layout
from ipmap.sources.tf_tree import Edge, TransformTree, clean_frame

KIND = "rosbag"
BAG_SUFFIXES = (".bag", ".db3", ".mcap")
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
BASE_FRAME_NAMES = ("base_link", "base_footprint", "base")


def is_bag(path: Path) -> bool:
    path = Path(path)
    if path.suffix in BAG_SUFFIXES and path.is_file():
        return True
    return path.is_dir() and (path / "metadata.yaml").is_file()


# -- opening -------------------------------------------------------------------------------


def _bag_name(paths: list[Path]) -> str:
    return str(paths[0]) if len(paths) == 1 else f"{paths[0]} (+{len(paths) - 1} files)"


@contextlib.contextmanager
def bag_errors(paths: list[Path]):
    """Turn whatever rosbags raises on a broken file into one BagError naming the bag."""
    try:
        yield
    except IpmapError:
        raise
    except Exception as exc:  # rosbags raises many types for damaged input; all mean "bad bag"
        text = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        raise BagError(f"{_bag_name(paths)}: cannot read bag: {text}") from None


def _typestore(paths: list[Path]):
    from rosbags.typesys import Stores, get_typestore

    # Bags that do not embed their message definitions (ROS 2 sqlite3 before Iron) are read
    # with the definitions of the distribution of their bag version.
    ros1 = paths[0].suffix == ".bag"
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def check_paths(paths: list[Path]) -> list[Path]:
    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.exists():
            raise BagError(f"{p}: no such bag")
        if not is_bag(p):
            raise BagError(f"{p}: not a ROS bag (.bag, .db3, .mcap or a ROS 2 bag folder)")
    if len(paths) > 1 and not all(p.suffix == ".bag" for p in paths):
        raise BagError(
            f"{_bag_name(paths)}: only ROS 1 .bag files can be given together (a "
            f"split ROS 2 bag is read from its folder)"
        )
    return paths


@contextlib.contextmanager
def open_reader(paths: list[Path]):
    """An open ``rosbags`` AnyReader over ``paths`` (several ROS 1 files are one recording)."""
    from rosbags.highlevel import AnyReader

    with bag_errors(paths):
        reader = AnyReader(paths, default_typestore=_typestore(paths))
        reader.open()
    try:
        with bag_errors(paths):
            yield reader
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def _is_ros1(conn) -> bool:
    return type(conn.ext).__name__ == "ConnectionExtRosbag1"


_U32 = struct.Struct("<I")


def peek_header(raw: bytes, ros1: bool) -> tuple[int, str] | None:
    """(stamp in ns, frame_id) of a serialised message that starts with a std_msgs/Header,
    read without deserialising the (large) rest; None when it does not look like one."""
    try:
        if ros1:  # uint32 seq, uint32 sec, uint32 nsec, uint32 len, bytes
            sec, nsec, n = struct.unpack_from("<III", raw, 4)
            start = 16
        else:  # CDR: 4-byte encapsulation, int32 sec, uint32 nanosec, uint32 len, bytes + NUL
            order = "<" if raw[1] & 1 else ">"
            sec, nsec, n = struct.unpack_from(order + "iII", raw, 4)
            start = 16
            n = max(n - 1, 0)
        if n > 4096 or start + n > len(raw) or nsec >= 1_000_000_000:
            return None
        return sec * 1_000_000_000 + nsec, raw[start : start + n].decode("utf-8", "replace")
    except (struct.error, IndexError):
        return None


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


# -- topics ---------------------------------------------------------------------------------


@dataclass
class TopicInfo:
    name: str
    msgtype: str
    count: int
    connections: list = field(default_factory=list)
    first_ns: int | None = None
    last_ns: int | None = None

    def rate_hz(self) -> float | None:
        if (
            self.first_ns is None
            or self.last_ns is None
            or self.count < 2
            or self.last_ns == self.first_ns
        ):
            return None
        return (self.count - 1) / ((self.last_ns - self.first_ns) * 1e-9)

    def describe(self) -> str:
        return f"{self.name} ({self.msgtype}, {self.count} msgs)"


def catalogue(reader) -> dict[str, TopicInfo]:
    topics: dict[str, TopicInfo] = {}
    for c in reader.connections:
        t = topics.get(c.topic)
        if t is None:
            t = topics[c.topic] = TopicInfo(c.topic, c.msgtype, 0)
        elif t.msgtype != c.msgtype:
            raise BagError(f"topic {c.topic}: carries two message types ({t.msgtype}, {c.msgtype})")
        t.count += c.msgcount
        t.connections.append(c)
    return topics


def find_topic(
    topics: dict[str, TopicInfo], name: str, allowed: tuple[str, ...], what: str, option: str
) -> TopicInfo:
    """A topic by name (a leading slash is optional), checked to carry one of ``allowed``."""
    t = topics.get(name) or topics.get("/" + name.lstrip("/")) or topics.get(name.lstrip("/"))
    if t is None:
        fitting = sorted(t.name for t in topics.values() if t.msgtype in allowed)
        have = ", ".join(fitting) if fitting else f"none of type {' or '.join(allowed)}"
        raise BagError(f"{setting(option, name)}: no such topic (candidates: {have})")
    if t.msgtype not in allowed:
        raise BagError(
            f"{setting(option, t.name)}: carries {t.msgtype}, not {what} ({' or '.join(allowed)})"
        )
    return t


def _first_message(reader, topic: TopicInfo):
    for conn, _, raw in reader.messages(connections=topic.connections):
        return reader.deserialize(raw, conn.msgtype)
    return None


def _plausible_depth(reader, topic: TopicInfo) -> bool:
    if topic.count == 0:
        return False
    if "depth" in topic.name.lower():
        return True
    msg = _first_message(reader, topic)
    if topic.msgtype.endswith("CompressedImage"):
        return "compresseddepth" in str(msg.format).lower()
    return str(msg.encoding).lower() in ("16uc1", "mono16", "32fc1")


def _ambiguous(what: str, candidates: list[TopicInfo], option: str) -> BagError:
    listed = "; ".join(t.describe() for t in candidates)
    return BagError(f"several {what} candidates: {listed}; choose one with {option}")


def choose_depth_topic(reader, topics: dict[str, TopicInfo], name: str | None) -> TopicInfo:
    if name:
        return find_topic(topics, name, IMAGE_TYPES, "a depth image", "depth_topic")
    images = [t for t in topics.values() if t.msgtype in IMAGE_TYPES]
    cands = [t for t in images if _plausible_depth(reader, t)]
    if len(cands) == 1:
        return cands[0]
    if not cands:
        extra = f" (image topics: {'; '.join(t.describe() for t in images)})" if images else ""
        raise BagError(f"no depth image topic (16UC1/32FC1 Image or compressedDepth){extra}")
    raise _ambiguous("depth topic", cands, setting("depth_topic"))


def _namespace(topic: str) -> str:
    return topic.rsplit("/", 1)[0]


def choose_info_topic(
    topics: dict[str, TopicInfo], name: str | None, depth: TopicInfo
) -> TopicInfo | None:
    if name:
        return find_topic(topics, name, (INFO_TYPE,), "camera info", "camera_info_topic")
    cands = [t for t in topics.values() if t.msgtype == INFO_TYPE and t.count > 0]
    if len(cands) <= 1:
        return cands[0] if cands else None
    # Prefer the camera_info next to the depth topic (longest namespace that contains it).
    scored = [
        (len(_namespace(t.name)), t)
        for t in cands
        if depth.name.startswith(_namespace(t.name) + "/")
    ]
    if scored:
        best = max(s for s, _ in scored)
        top = [t for s, t in scored if s == best]
        if len(top) == 1:
            return top[0]
        cands = top
    raise _ambiguous("camera info", cands, setting("camera_info_topic"))


# -- gathering ------------------------------------------------------------------------------


@dataclass
class Gathered:
    """What one pass over the small messages found."""

    depth_log_ns: list = field(default_factory=list)
    depth_stamp_ns: list = field(default_factory=list)
    depth_frames: dict = field(default_factory=dict)
    """frame_id -> number of depth messages."""
    first_depth: tuple[Any, str] | None = None
    """(message, msgtype) of the first depth message."""
    info: object | None = None
    info_changes: int = 0
    tree: TransformTree = field(default_factory=TransformTree)
    poses: dict = field(default_factory=dict)
    """pose topic -> dict(parent, child, stamps, rows)."""


def _tf_static(topic: str) -> bool:
    return topic.rstrip("/").endswith("tf_static")


def _pose_of(msg, msgtype: str):
    if msgtype.endswith("Odometry") or msgtype.endswith("PoseWithCovarianceStamped"):
        return msg.pose.pose
    return msg.pose


def _k_of(info) -> np.ndarray:
    k = getattr(info, "k", None)
    if k is None:
        k = info.K  # ROS 1 field name
    return np.asarray(k, dtype=np.float64).reshape(-1)


def gather(
    reader,
    topics: dict[str, TopicInfo],
    depth: TopicInfo | None,
    info: TopicInfo | None,
    pose_topics: list[TopicInfo],
    use_log_time: bool,
    stats: bool = False,
    ref_ns: int = 0,
) -> Gathered:
    """One pass over the chosen connections (or every connection, with ``stats``).

    Transform and pose times are stored as seconds after ``ref_ns``: float seconds since
    1970 resolve only ~0.2 us, which at walking speed is already a micrometre."""
    g = Gathered()
    tf_topics = [t for t in topics.values() if t.msgtype in TF_TYPES]
    wanted = list(tf_topics) + list(pose_topics)
    if depth is not None:
        wanted.append(depth)
    if info is not None:
        wanted.append(info)
    conns = [c for t in (topics.values() if stats else wanted) for c in t.connections]
    if not conns:
        return g
    role: dict[int, TopicInfo] = {}
    for want in wanted:
        for c in want.connections:
            role[c.id] = want
    first_info_k = None
    for conn, log_ns, raw in reader.messages(connections=conns):
        topic = topics[conn.topic]
        if stats:
            if topic.first_ns is None:
                topic.first_ns = log_ns
            topic.last_ns = log_ns
        t = role.get(conn.id)
        if t is None:
            continue
        if depth is not None and t is depth:
            head = peek_header(raw, _is_ros1(conn))
            if head is None or g.first_depth is None:
                msg = reader.deserialize(raw, conn.msgtype)
                head = (_stamp_ns(msg.header), msg.header.frame_id)
                if g.first_depth is None:
                    g.first_depth = (msg, conn.msgtype)
            g.depth_log_ns.append(log_ns)
            g.depth_stamp_ns.append(head[0])
            fid = clean_frame(head[1])
            g.depth_frames[fid] = g.depth_frames.get(fid, 0) + 1
            continue
        msg = reader.deserialize(raw, conn.msgtype)
        if info is not None and t is info:
            k = _k_of(msg)
            if first_info_k is None:
                g.info, first_info_k = msg, k
            elif not np.array_equal(k, first_info_k):
                g.info_changes += 1
        elif t.msgtype in TF_TYPES:
            static = _tf_static(t.name)
            for tr in msg.transforms:
                stamp = log_ns if use_log_time else _stamp_ns(tr.header)
                v, q = tr.transform.translation, tr.transform.rotation
                g.tree.add(
                    tr.header.frame_id,
                    tr.child_frame_id,
                    (stamp - ref_ns) * 1e-9,
                    (v.x, v.y, v.z),
                    (q.x, q.y, q.z, q.w),
                    static=static,
                    source=t.name,
                )
        else:
            p = _pose_of(msg, conn.msgtype)
            rec = g.poses.setdefault(
                t.name,
                {
                    "parent": clean_frame(msg.header.frame_id),
                    "child": clean_frame(getattr(msg, "child_frame_id", "")),
                    "stamps": [],
                    "rows": [],
                },
            )
            stamp = log_ns if use_log_time else _stamp_ns(msg.header)
            rec["stamps"].append((stamp - ref_ns) * 1e-9)
            rec["rows"].append(
                (
                    p.position.x,
                    p.position.y,
                    p.position.z,
                    p.orientation.x,
                    p.orientation.y,
                    p.orientation.z,
                    p.orientation.w,
                )
            )
    return g


# -- poses ------------------------------------------------------------------------------------


def parse_extrinsic(value) -> np.ndarray:
    """``--extrinsic``: ``x,y,z,qx,qy,qz,qw`` (static_transform_publisher order) or a file,
    either an iPlanner ``camera_extrinsic.txt`` line ``[qx, qy, qz, qw, x, y, z]`` or 16
    numbers (4x4 row-major). Returns T_base_cam."""
    if isinstance(value, str | Path):
        path = Path(value)
        if not path.is_file():
            raise ConfigError(f"{setting('extrinsic', str(value))}: no such file")
        row = read_single_line(path, (7, 16))
        if row.size == 16:
            T = row.reshape(4, 4)
            if rotation_error(T) or not np.allclose(T[3], (0, 0, 0, 1)):
                raise ConfigError(f"{path}: not a rigid 4x4 transform")
            return T
        xyz, q = row[4:7], row[:4]
    else:
        vals = np.asarray(value, dtype=np.float64).reshape(-1)
        if vals.size != 7:
            raise ConfigError(f"{setting('extrinsic')} needs x,y,z,qx,qy,qz,qw or a file")
        xyz, q = vals[:3], vals[3:]
    if not quat_is_unit(q):
        raise ConfigError(f"{setting('extrinsic')}: quaternion {list(q)} is not unit length")
    return pose_matrix(xyz, q / np.linalg.norm(q))


@dataclass
class PoseChoice:
    mode: str
    """``tf`` or ``topic``."""
    topic: str | None
    note: str


def _dynamic_chain(tree: TransformTree, frame: str) -> bool:
    if frame not in tree.frames():
        return False
    return any(not tree.edges[f].static for f in tree.chain_up(frame)[:-1])


def choose_pose_source(
    tree: TransformTree, topics: dict[str, TopicInfo], camera_frame: str, name: str | None
) -> PoseChoice:
    if name and name.strip("/") == "tf":
        return PoseChoice("tf", None, "camera poses from the TF tree (--pose-topic tf)")
    if name:
        t = find_topic(topics, name, POSE_TYPES, "poses", "pose_topic")
        return PoseChoice("topic", t.name, f"camera poses from {t.name} ({t.msgtype})")
    if _dynamic_chain(tree, camera_frame):
        return PoseChoice(
            "tf",
            None,
            f"camera poses from the TF tree ({camera_frame} is "
            f"connected to {tree.root(camera_frame)} by /tf)",
        )
    cands = [t for t in topics.values() if t.msgtype in POSE_TYPES and t.count > 0]
    if len(cands) == 1:
        return PoseChoice(
            "topic", cands[0].name, f"camera poses from {cands[0].name} ({cands[0].msgtype})"
        )
    if not cands:
        raise BagError(
            f"no pose source: the camera frame {camera_frame!r} has no moving TF "
            f"chain and there is no Odometry / PoseStamped topic"
        )
    raise _ambiguous(
        "pose topic", cands, f"{setting('pose_topic')} (or {setting('pose_topic', 'tf')})"
    )


def _install_pose_topic(
    tree: TransformTree,
    rec: dict,
    topic: str,
    camera_frame: str,
    base_frame: str | None,
    has_extrinsic: bool,
) -> tuple[str, str, list]:
    notes = []
    parent = rec["parent"] or "world"
    child = rec["child"] or base_frame
    if not child:
        # A robot pose (amcl_pose, a mocap PoseStamped) is usually of the base the camera is
        # mounted on; take the base frame from the camera's static TF chain when there is one.
        static_base = None
        if not has_extrinsic and camera_frame in tree.frames():
            chain = tree.chain_up(camera_frame)
            for lower, f in zip(chain, chain[1:], strict=False):
                if not tree.edges[lower].static:
                    break
                if f in BASE_FRAME_NAMES:
                    static_base = f
                    break
        if has_extrinsic:
            child, what = "base", "the robot base (--extrinsic)"
        elif static_base:
            child, what = static_base, f"{static_base} (the camera's static TF parent)"
        else:
            child, what = camera_frame, f"the camera ({camera_frame})"
        notes.append(
            f"{topic} has no child frame: taken as the pose of {what}; set --base-frame to change"
        )
    tree.remove_child(child)
    edge = Edge(parent, child, static=False, source=topic)
    for s, row in zip(rec["stamps"], rec["rows"], strict=True):
        if np.all(np.isfinite(row)) and quat_is_unit(np.asarray(row[3:])):
            edge.stamps.append(s)
            edge.values.append(row)
    if not edge.stamps:
        raise BagError(f"topic {topic}: no pose with a finite position and unit quaternion")
    tree.set_edge(edge)
    return parent, child, notes


# -- the source --------------------------------------------------------------------------------


def _camera_from(
    layout: DepthLayout, info, intrinsics, info_topic: str | None, notes: list[str]
) -> Camera:
    if intrinsics is not None:
        fx, fy, cx, cy = (float(v) for v in intrinsics)
        notes.append("intrinsics: --intrinsics")
    elif info is not None:
        k = _k_of(info)
        if k.size != 9 or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
            raise BagError(
                f"topic {info_topic}: camera info K {list(k)} is not a calibration "
                f"(pass {PASS_INTRINSICS})"
            )
        w, h = int(info.width), int(info.height)
        if (w, h) != (0, 0) and (w, h) != (layout.width, layout.height):
            raise BagError(
                f"topic {info_topic}: camera info is {w}x{h} but the depth images "
                f"are {layout.width}x{layout.height}"
            )
        fx, fy, cx, cy = (float(v) for v in (k[0], k[4], k[2], k[5]))
        notes.append(f"intrinsics: {info_topic}")
    else:
        raise BagError(
            f"no camera info topic: pass {PASS_INTRINSICS} (or {setting('camera_info_topic')})"
        )
    return Camera(layout.width, layout.height, fx, fy, cx, cy, layout.depth_scale_m)


@contextlib.contextmanager
def _named(name: str):
    """Prefix the bag's name to errors raised without it."""
    try:
        yield
    except BagError as exc:
        if str(exc).startswith(name):
            raise
        raise BagError(f"{name}: {exc}") from None


def open_bag(paths: list[Path] | Path, cfg: SourceConfig | None = None) -> Sequence:
    """Open a recording as a :class:`Sequence` with synchronised camera poses."""
    cfg = cfg or SourceConfig()
    paths = check_paths(paths if isinstance(paths, list | tuple) else [paths])
    name = _bag_name(paths)
    with _named(name):
        return _open_bag(paths, cfg, name)


def _open_bag(paths: list[Path], cfg: SourceConfig, name: str) -> Sequence:
    if cfg.time_source not in ("header", "log"):
        raise ConfigError(f"time source must be 'header' or 'log', got {cfg.time_source!r}")
    use_log = cfg.time_source == "log"
    tol = cfg.sync_tolerance_s
    notes: list[str] = []
    with open_reader(paths) as reader:
        topics = catalogue(reader)
        if not topics or sum(t.count for t in topics.values()) == 0:
            raise BagError("the bag holds no messages")
        depth = choose_depth_topic(reader, topics, cfg.depth_topic)
        if depth.count == 0:
            raise BagError(f"depth topic {depth.name} has no messages")
        info = choose_info_topic(topics, cfg.camera_info_topic, depth)
        pose_cands = [t for t in topics.values() if t.msgtype in POSE_TYPES]
        if cfg.pose_topic and cfg.pose_topic.strip("/") != "tf":
            pose_cands = [find_topic(topics, cfg.pose_topic, POSE_TYPES, "poses", "pose_topic")]
        # Times are kept relative to the first depth image (bag start times can be 0 when a
        # publisher logs with zero stamps).
        ref_ns = int(next(reader.messages(connections=depth.connections))[1])
        g = gather(reader, topics, depth, info, pose_cands, use_log, ref_ns=ref_ns)
    if g.first_depth is None:
        raise BagError(f"depth topic {depth.name}: no message could be read")
    notes.append(f"depth: {depth.name} ({depth.msgtype}, {g.first_depth[0].header.frame_id})")
    layout = depth_layout(*g.first_depth, depth.name)
    camera = _camera_from(layout, g.info, cfg.intrinsics, info.name if info else None, notes)
    if g.info_changes:
        notes.append(f"camera info K changed {g.info_changes} times; the first one is used")

    camera_frame = clean_frame(
        cfg.camera_frame or max(g.depth_frames, key=g.depth_frames.__getitem__)
    )
    if len(g.depth_frames) > 1 and not cfg.camera_frame:
        notes.append(
            f"depth frame ids differ ({', '.join(sorted(g.depth_frames))}); using {camera_frame}"
        )
    tree = g.tree
    for reason, n in tree.rejected.items():
        notes.append(f"ignored {n} transforms: {reason}")
    extrinsic = parse_extrinsic(cfg.extrinsic) if cfg.extrinsic is not None else None
    choice = choose_pose_source(tree, topics, camera_frame, cfg.pose_topic)
    notes.append(choice.note)
    base_frame = clean_frame(cfg.base_frame) if cfg.base_frame else None
    world = None
    if choice.mode == "topic":
        assert choice.topic is not None, "a pose choice of mode 'topic' names its topic"
        rec = g.poses.get(choice.topic)
        if rec is None:
            raise BagError(f"topic {choice.topic}: no messages")
        parent, child, more = _install_pose_topic(
            tree, rec, choice.topic, camera_frame, base_frame, extrinsic is not None
        )
        notes += more
        world = parent
        if child != camera_frame and base_frame is None:
            base_frame = child
    if extrinsic is not None:
        if base_frame is None:
            raise ConfigError(
                f"{setting('extrinsic')} attaches the camera to a base frame: "
                f"give {setting('base_frame')} (or a pose topic)"
            )
        tree.remove_child(camera_frame)
        edge = Edge(base_frame, camera_frame, static=True, source="--extrinsic")
        t, q = matrix_to_translation_quat(extrinsic)
        edge.stamps.append(0.0)
        edge.values.append((*t, *q))
        tree.set_edge(edge)
    if camera_frame not in tree.frames():
        raise BagError(
            f"{name}: camera frame {camera_frame!r} is not in the TF tree and no "
            f"pose topic gives it (frames: {', '.join(sorted(tree.frames()))}); "
            f"pass {setting('extrinsic')} with {setting('base_frame')}, or "
            f"{setting('camera_frame')}"
        )
    world = clean_frame(cfg.world_frame) if cfg.world_frame else (world or tree.root(camera_frame))

    stamp_ns = np.asarray(g.depth_log_ns if use_log else g.depth_stamp_ns, dtype=np.int64)
    stamps = (stamp_ns - ref_ns) * 1e-9
    T_world_cam, valid, dropped = tree.lookup(world, camera_frame, stamps, tol)
    if base_frame is None and choice.mode == "tf":
        base_frame = next(
            (f for f in tree.chain_up(camera_frame)[1:] if f in BASE_FRAME_NAMES), None
        )
    T_base_cam = T_world_base = None
    if base_frame is not None and base_frame in tree.frames():
        if tree.is_static(base_frame, camera_frame):
            T_base_cam, _, _ = tree.lookup(base_frame, camera_frame, stamps[:1], tol)
            T_base_cam = T_base_cam[0]
            T_world_base = T_world_cam @ invert(T_base_cam)
            notes.append(f"base frame: {base_frame}")
        else:
            notes.append(
                f"base frame {base_frame}: the camera moves relative to it; base "
                f"poses are not recorded"
            )
    n_msgs = len(stamps)
    keep = np.flatnonzero(valid)
    if len(keep) == 0:
        span = _pose_span(tree, world, camera_frame)
        raise DataError(
            f"{name}: no depth image of {depth.name} has a {world}->{camera_frame} pose "
            f"within {tol * 1e3:g} ms (seconds after the bag start: images "
            f"{stamps.min():.3f} to {stamps.max():.3f}, poses {span}); try "
            f"{setting('time_source', 'log')} or a larger {setting('sync_tolerance_s')}"
        )
    order_ok = bool(np.all(np.diff(stamps) >= 0))
    if not order_ok:
        notes.append("depth stamps are not in recording order (kept in recording order)")
    notes.append(
        f"world frame {world}, camera frame {camera_frame}, time from "
        f"{'log times' if use_log else 'header stamps'}"
    )
    log_ns = np.asarray(g.depth_log_ns, dtype=np.int64)
    reader_fn = _DepthReader(paths, depth.name, layout, log_ns)
    seq = Sequence(
        kind=KIND,
        path=name,
        camera=camera,
        timestamps_s=stamp_ns[keep] * 1e-9,
        T_world_cam=T_world_cam[keep],
        read_depth=reader_fn.read,
        source_indices=keep,
        T_world_base=None if T_world_base is None else T_world_base[keep],
        T_base_cam=T_base_cam,
        dropped=dropped,
        notes=notes,
        stream_depth=reader_fn.stream,
    )
    if len(keep) < n_msgs:
        notes.append(f"{n_msgs - len(keep)} of {n_msgs} depth images have no pose")
    return seq


def _pose_span(tree: TransformTree, world: str, camera_frame: str) -> str:
    try:
        edges_s, edges_t = tree.path(world, camera_frame)
    except BagError as exc:
        return str(exc)
    dyn = [e for e in edges_s + edges_t if not e.static]
    if not dyn:
        return "static"
    parts = []
    for e in dyn:
        s, _ = e.arrays()
        parts.append(f"{e.name} {s.min():.3f} to {s.max():.3f}")
    return ", ".join(parts)


class _DepthReader:
    """Reads depth messages back by their position on the depth topic."""

    def __init__(self, paths: list[Path], topic: str, layout: DepthLayout, log_ns: np.ndarray):
        self.paths, self.topic, self.layout, self.log_ns = paths, topic, layout, log_ns

    def _decode(self, reader, conn, raw: bytes, index: int) -> np.ndarray:
        with bag_errors(self.paths):
            msg = reader.deserialize(raw, conn.msgtype)
        img = decode_depth(msg, conn.msgtype, self.topic)
        lay = self.layout
        if img.shape != (lay.height, lay.width) or str(img.dtype) != lay.dtype:
            raise BagError(
                f"topic {self.topic}: message {index} is {img.shape[1]}x"
                f"{img.shape[0]} {img.dtype}, the first was {lay.width}x"
                f"{lay.height} {lay.dtype}"
            )
        return img

    def _conns(self, reader) -> list:
        return [c for c in reader.connections if c.topic == self.topic]

    def read(self, index: int) -> np.ndarray:
        """Random access to one image (opens the bag: prefer ``stream`` for many)."""
        t = int(self.log_ns[index])
        k = index - int(np.searchsorted(self.log_ns, t, side="left"))
        with open_reader(self.paths) as reader:
            for j, (conn, _, raw) in enumerate(
                reader.messages(connections=self._conns(reader), start=t, stop=t + 1)
            ):
                if j == k:
                    return self._decode(reader, conn, raw, index)
        raise BagError(f"topic {self.topic}: message {index} is no longer in the bag")

    def stream(
        self, indices: np.ndarray, prefetch: int = 4, workers: int = 2
    ) -> Iterator[np.ndarray]:
        """Images at increasing positions ``indices``, read in one pass and decoded ahead in
        threads (PNG decoding releases the GIL)."""
        indices = np.asarray(indices, dtype=np.int64)
        if len(indices) == 0:
            return
        if np.any(np.diff(indices) <= 0):
            raise ValueError("stream() needs increasing indices")
        first = int(indices[0])
        start = int(self.log_ns[first])
        pos = int(np.searchsorted(self.log_ns, start, side="left"))
        with open_reader(self.paths) as reader, ThreadPoolExecutor(workers) as pool:
            pending: deque = deque()
            want = 0
            for conn, _, raw in reader.messages(connections=self._conns(reader), start=start):
                if pos == indices[want]:
                    pending.append(pool.submit(self._decode, reader, conn, raw, pos))
                    want += 1
                    if len(pending) > prefetch:
                        yield pending.popleft().result()
                    if want == len(indices):
                        break
                pos += 1
            while pending:
                yield pending.popleft().result()
        if want < len(indices):
            raise BagError(f"topic {self.topic}: the bag ended before message {int(indices[want])}")


def inspect_bag(paths: list[Path] | Path, cfg: SourceConfig | None = None) -> dict:
    """Topics, TF tree and the sources ``open_bag`` would pick, as a JSON-friendly dict."""
    cfg = cfg or SourceConfig()
    paths = check_paths(paths if isinstance(paths, list | tuple) else [paths])
    with open_reader(paths) as reader:
        topics = catalogue(reader)
        start, end = reader.start_time, reader.end_time
        g = gather(reader, topics, None, None, [], cfg.time_source == "log", stats=True)
        storage = "ROS 1" if paths[0].suffix == ".bag" else "ROS 2"
        report = {
            "bag": _bag_name(paths),
            "format": storage,
            "messages": int(sum(t.count for t in topics.values())),
            "start_s": start * 1e-9 if topics and start < 2**63 - 1 else None,
            "duration_s": (end - start) * 1e-9 if topics and end > start else 0.0,
            "topics": [
                {
                    "topic": t.name,
                    "type": t.msgtype,
                    "count": t.count,
                    "rate_hz": None if (hz := t.rate_hz()) is None else round(hz, 3),
                    "first_s": None if t.first_ns is None else t.first_ns * 1e-9,
                    "last_s": None if t.last_ns is None else t.last_ns * 1e-9,
                }
                for t in sorted(topics.values(), key=lambda t: t.name)
            ],
            "tf_tree": g.tree.describe_lines(),
        }
    try:
        seq = open_bag(paths, cfg)
        report["selection"] = {
            "frames_with_pose": len(seq),
            "dropped": seq.dropped,
            "camera": seq.camera.describe(),
            "notes": seq.notes,
        }
    except IpmapError as exc:
        report["selection"] = {"error": str(exc)}
    return report


def format_inspect(report: dict) -> list[str]:
    lines = [
        f"bag: {report['bag']} ({report['format']}, {report['messages']} messages, "
        f"{report['duration_s']:.2f} s)"
    ]
    if report["topics"]:
        w = max(len(t["topic"]) for t in report["topics"])
        wt = max(len(t["type"]) for t in report["topics"])
        t_start = report["start_s"] or 0.0
        lines.append("topics: (span in seconds after the bag start)")
        for t in report["topics"]:
            rate = f"{t['rate_hz']:.2f} Hz" if t["rate_hz"] else "-"
            span = (
                f"{t['first_s'] - t_start:8.3f} - {t['last_s'] - t_start:8.3f} s"
                if t["first_s"] is not None
                else ""
            )
            lines.append(
                f"  {t['topic']:<{w}}  {t['type']:<{wt}}  {t['count']:>7}  {rate:>11}  {span}"
            )
    else:
        lines.append("topics: none")
    lines.append("tf tree:" if report["tf_tree"] else "tf tree: none")
    lines += [f"  {line}" for line in report["tf_tree"]]
    sel = report["selection"]
    if "error" in sel:
        lines.append(f"as a depth source: not usable: {sel['error']}")
    else:
        lines.append(
            f"as a depth source: {sel['frames_with_pose']} frames with poses, "
            f"camera {sel['camera']}"
        )
        lines += [f"  {n}" for n in sel["notes"]]
        for reason, n in sel["dropped"].items():
            lines.append(f"  dropped {n}: {reason}")
    return lines


class RosbagSource:
    """Source type ``rosbag``: ROS 1 ``.bag`` files (one or several of one recording), ROS 2
    bag folders, ``.db3`` and ``.mcap`` files."""

    name = KIND
    description = "ROS bags"
    own_fields = frozenset(
        {
            "depth_topic",
            "camera_info_topic",
            "pose_topic",
            "world_frame",
            "camera_frame",
            "base_frame",
            "extrinsic",
            "time_source",
        }
    )

    def looks_like(self, path: Path) -> bool:
        return is_bag(path)

    def open(self, paths: list[Path], cfg: SourceConfig) -> Sequence:
        return open_bag(paths, cfg)


SOURCE = SOURCE_KINDS.register(RosbagSource())

__all__ = [
    "KIND",
    "SOURCE",
    "RosbagSource",
    "format_inspect",
    "inspect_bag",
    "is_bag",
    "open_bag",
    "parse_extrinsic",
    "peek_header",
]
