"""Writing small ROS bags in tests with the rosbags writers (ROS 1, ROS 2 sqlite3 and MCAP)."""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

from ipmap.geometry.transforms import matrix_to_translation_quat


class BagWriter:
    """``with BagWriter(path, "ros1" | "sqlite3" | "mcap") as w: w.image(...)``."""

    def __init__(self, path: Path, kind: str):
        self.path, self.kind = Path(path), kind
        self.ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:  # not in rosbags' Noetic store
            from rosbags.typesys import get_types_from_msg

            self.ts.register(
                get_types_from_msg(
                    "geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"
                )
            )
        self.conns: dict = {}

    def __enter__(self) -> BagWriter:
        if self.kind == "ros1":
            from rosbags.rosbag1 import Writer

            self.w = Writer(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if self.kind == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer(self.path, version=9, storage_plugin=plugin)
        self.w.open()
        return self

    def __exit__(self, *exc) -> None:
        self.w.close()

    # -- message construction ---------------------------------------------------------------
    def msg(self, msgtype: str, **fields):
        cls = self.ts.types[msgtype]
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in fields.items() if k in names or k.lower() in names})

    def header(self, stamp_ns: int, frame_id: str):
        t = self.msg(
            "builtin_interfaces/msg/Time",
            sec=int(stamp_ns // 1_000_000_000),
            nanosec=int(stamp_ns % 1_000_000_000),
        )
        return self.msg("std_msgs/msg/Header", seq=0, stamp=t, frame_id=frame_id)

    def write(self, topic: str, msgtype: str, msg, log_ns: int) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        data = (
            self.ts.serialize_ros1(msg, msgtype)
            if self.kind == "ros1"
            else self.ts.serialize_cdr(msg, msgtype)
        )
        self.w.write(self.conns[topic], int(log_ns), data)

    # -- typed helpers ------------------------------------------------------------------------
    def image(
        self,
        topic: str,
        stamp_ns: int,
        img: np.ndarray,
        encoding: str,
        frame_id: str = "cam",
        log_ns: int | None = None,
        bigendian: bool = False,
        pad: int = 0,
        data: bytes | None = None,
        size: tuple | None = None,
    ) -> None:
        h, w = img.shape
        arr = img.astype(img.dtype.newbyteorder(">" if bigendian else "<"))
        rows = arr.view(np.uint8).reshape(h, -1)
        if pad:
            rows = np.hstack([rows, np.full((h, pad), 0xAB, np.uint8)])
        payload = np.frombuffer(data, np.uint8) if data is not None else rows.reshape(-1)
        w_, h_ = size or (w, h)
        m = self.msg(
            "sensor_msgs/msg/Image",
            header=self.header(stamp_ns, frame_id),
            height=h_,
            width=w_,
            encoding=encoding,
            is_bigendian=int(bigendian),
            step=rows.shape[1],
            data=payload.copy(),
        )
        self.write(topic, "sensor_msgs/msg/Image", m, stamp_ns if log_ns is None else log_ns)

    def compressed_depth(
        self,
        topic: str,
        stamp_ns: int,
        depth_mm: np.ndarray,
        frame_id: str = "cam",
        log_ns: int | None = None,
        float_m: np.ndarray | None = None,
    ) -> None:
        """compressed_depth_image_transport's format: 16UC1 PNG, or 32FC1 as quantised inverse
        depth (v = A / d + B), each behind the 12-byte config header."""
        if float_m is None:
            header = struct.pack("<iff", 0, 0.0, 0.0)
            png = cv2.imencode(".png", depth_mm)[1].tobytes()
            fmt = "16UC1; compressedDepth png"
        else:
            quant_a, quant_b = 100.0, 0.5
            v = np.zeros(float_m.shape, np.uint16)
            ok = np.isfinite(float_m) & (float_m > 0)
            v[ok] = np.round(quant_a / float_m[ok] + quant_b).astype(np.uint16)
            header = struct.pack("<iff", 0, quant_a, quant_b)
            png = cv2.imencode(".png", v)[1].tobytes()
            fmt = "32FC1; compressedDepth png"
        m = self.msg(
            "sensor_msgs/msg/CompressedImage",
            header=self.header(stamp_ns, frame_id),
            format=fmt,
            data=np.frombuffer(header + png, np.uint8).copy(),
        )
        self.write(
            topic, "sensor_msgs/msg/CompressedImage", m, stamp_ns if log_ns is None else log_ns
        )

    def camera_info(
        self,
        topic: str,
        stamp_ns: int,
        w: int,
        h: int,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        frame_id: str = "cam",
    ) -> None:
        K = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], np.float64)
        P = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], np.float64)
        R = np.eye(3).reshape(-1)
        roi = self.msg(
            "sensor_msgs/msg/RegionOfInterest",
            x_offset=0,
            y_offset=0,
            height=0,
            width=0,
            do_rectify=False,
        )
        fields = dict(
            header=self.header(stamp_ns, frame_id),
            height=h,
            width=w,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
        )
        if self.kind == "ros1":
            fields.update(D=np.zeros(5), K=K, R=R, P=P)
        else:
            fields.update(d=np.zeros(5), k=K, r=R, p=P)
        cls = self.ts.types["sensor_msgs/msg/CameraInfo"]
        self.write(topic, "sensor_msgs/msg/CameraInfo", cls(**fields), stamp_ns)

    def _transform(self, stamp_ns: int, parent: str, child: str, T: np.ndarray):
        t, q = matrix_to_translation_quat(T)
        tr = self.msg(
            "geometry_msgs/msg/Transform",
            translation=self.msg("geometry_msgs/msg/Vector3", x=t[0], y=t[1], z=t[2]),
            rotation=self.msg("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        return self.msg(
            "geometry_msgs/msg/TransformStamped",
            header=self.header(stamp_ns, parent),
            child_frame_id=child,
            transform=tr,
        )

    def tf(
        self,
        stamp_ns: int,
        edges: list[tuple[str, str, np.ndarray]],
        static: bool = False,
        log_ns: int | None = None,
    ) -> None:
        m = self.msg(
            "tf2_msgs/msg/TFMessage",
            transforms=[self._transform(stamp_ns, p, c, T) for p, c, T in edges],
        )
        self.write(
            "/tf_static" if static else "/tf",
            "tf2_msgs/msg/TFMessage",
            m,
            stamp_ns if log_ns is None else log_ns,
        )

    def _pose(self, T: np.ndarray):
        t, q = matrix_to_translation_quat(T)
        return self.msg(
            "geometry_msgs/msg/Pose",
            position=self.msg("geometry_msgs/msg/Point", x=t[0], y=t[1], z=t[2]),
            orientation=self.msg("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    def pose_stamped(
        self, topic: str, stamp_ns: int, frame_id: str, T: np.ndarray, log_ns: int | None = None
    ) -> None:
        m = self.msg(
            "geometry_msgs/msg/PoseStamped",
            header=self.header(stamp_ns, frame_id),
            pose=self._pose(T),
        )
        self.write(
            topic, "geometry_msgs/msg/PoseStamped", m, stamp_ns if log_ns is None else log_ns
        )

    def pose_with_covariance(self, topic: str, stamp_ns: int, frame_id: str, T: np.ndarray) -> None:
        pwc = self.msg(
            "geometry_msgs/msg/PoseWithCovariance", pose=self._pose(T), covariance=np.zeros(36)
        )
        m = self.msg(
            "geometry_msgs/msg/PoseWithCovarianceStamped",
            header=self.header(stamp_ns, frame_id),
            pose=pwc,
        )
        self.write(topic, "geometry_msgs/msg/PoseWithCovarianceStamped", m, stamp_ns)

    def odometry(self, topic: str, stamp_ns: int, frame_id: str, child: str, T: np.ndarray) -> None:
        cov = np.zeros(36)
        pwc = self.msg("geometry_msgs/msg/PoseWithCovariance", pose=self._pose(T), covariance=cov)
        zero = self.msg("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
        twist = self.msg(
            "geometry_msgs/msg/TwistWithCovariance",
            twist=self.msg("geometry_msgs/msg/Twist", linear=zero, angular=zero),
            covariance=cov,
        )
        m = self.msg(
            "nav_msgs/msg/Odometry",
            header=self.header(stamp_ns, frame_id),
            child_frame_id=child,
            pose=pwc,
            twist=twist,
        )
        self.write(topic, "nav_msgs/msg/Odometry", m, stamp_ns)
