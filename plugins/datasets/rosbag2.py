"""``rosbag2``: a ROS 2 bag (sqlite3 or mcap) read with the pure-Python ``rosbags`` package, no ROS
install needed.

Topics (parameters; the defaults are the names of the RealSense ROS 2 wrapper 4.5x, camera
``camera`` in namespace ``camera``):
  ``color_topic``        sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) or CompressedImage
  ``depth_topic``        sensor_msgs/Image registered to the colour camera (16UC1 in
                         ``depth_scale`` units per metre, REP 118's millimetres by default; 32FC1
                         in metres) or CompressedImage in ``compressedDepth`` PNG form
  ``camera_info_topic``  sensor_msgs/CameraInfo of the colour camera (the first message is used)
Poses: ``pose_source=tf`` looks up ``world_frame`` -> the camera frame in ``/tf`` and
``/tf_static``; ``pose_source=odometry`` takes nav_msgs/Odometry on ``odometry_topic`` (its
frame -> its child frame) and the rest of the chain from ``/tf_static``. The camera frame is
``camera_frame`` or else the colour images' ``header.frame_id``, which ROS drivers set to the
optical frame (REP 103: x right, y down, z forward, omnimap's axes).

Each colour image is paired with the depth image nearest in time (header stamps) within
``sync_tolerance`` seconds; its pose is interpolated (linear position, spherical rotation)
between the two transforms around its stamp, which must each be within ``pose_tolerance``
seconds of it. Images without a partner or a pose are dropped, with a warning that counts them.
A colour image larger than the depth image is resized to it, the intrinsics with it.
"""

from __future__ import annotations

import bisect
import logging
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import cv2
import numpy as np
from omegaconf import MISSING
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation, Slerp

from omnimap_core.geometry import quaternion_to_matrix
from omnimap_core.interfaces import DatasetSource, Frame, PluginSpec, hookimpl
from omnimap_core.interfaces.errors import ConfigError, DatasetError

from ._sequence import SequenceOptions, apply_resize_and_trunc, color_at_depth_resolution, select_frames

log = logging.getLogger(__name__)

TF_TOPICS = ("/tf", "/tf_static")
POSE_SOURCES = ("tf", "odometry")
#: colour encodings -> (channels, OpenCV conversion to RGB or None)
COLOR_ENCODINGS = {"rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB),
                   "bgra8": (4, cv2.COLOR_BGRA2RGB), "mono8": (1, cv2.COLOR_GRAY2RGB)}
#: compressedDepth messages start with a 12-byte header (format, depth quantisation) before the PNG
COMPRESSED_DEPTH_HEADER = 12


@dataclass
class Rosbag2Config(SequenceOptions):
    #: the bag directory (holding metadata.yaml) or its single .db3 / .mcap file
    root: str = MISSING
    color_topic: str = "/camera/camera/color/image_raw"
    depth_topic: str = "/camera/camera/aligned_depth_to_color/image_raw"
    camera_info_topic: str = "/camera/camera/color/camera_info"
    #: tf (``/tf`` + ``/tf_static``) or odometry (``odometry_topic`` + ``/tf_static``)
    pose_source: str = "tf"
    world_frame: str = "map"
    #: null: the colour images' header.frame_id
    camera_frame: Optional[str] = None
    odometry_topic: Optional[str] = None
    #: the most seconds between a colour image and its depth image
    sync_tolerance: float = 0.02
    #: the most seconds between a colour image and each of the two transforms its pose is interpolated from
    pose_tolerance: float = 0.1
    #: raw 16UC1 depth units per metre (REP 118: millimetres)
    depth_scale: float = 1000.0


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _transform_matrix(translation, rotation, where: str) -> np.ndarray:
    T = np.eye(4)
    try:
        T[:3, :3] = quaternion_to_matrix(rotation.x, rotation.y, rotation.z, rotation.w)
    except ValueError as exc:  # a zero quaternion
        raise DatasetError(f"rosbag2: {where}: {exc}") from None
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


class TransformBuffer:
    """The bag's transform tree: static edges and time series of dynamic ones (parent -> child,
    T_parent_child), looked up along the tree's path between two frames at a time."""

    def __init__(self):
        self.static: dict[str, tuple[str, np.ndarray]] = {}
        self.dynamic: dict[str, tuple[str, list[float], list[np.ndarray]]] = {}

    def add(self, parent: str, child: str, stamp: float, T_parent_child: np.ndarray, static: bool) -> None:
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if static:
            self.static[child] = (parent, T_parent_child)
            return
        known_parent, stamps, poses = self.dynamic.setdefault(child, (parent, [], []))
        if known_parent != parent:
            raise DatasetError(f"rosbag2: frame '{child}' has two parents in the transforms ('{known_parent}', '{parent}')")
        at = bisect.bisect(stamps, stamp)
        stamps.insert(at, stamp)
        poses.insert(at, T_parent_child)

    def _parent(self, frame: str) -> str | None:
        if frame in self.static:
            return self.static[frame][0]
        if frame in self.dynamic:
            return self.dynamic[frame][0]
        return None

    def _edge(self, child: str, stamp: float, tolerance: float) -> np.ndarray | None:
        if child in self.static:
            return self.static[child][1]
        _, stamps, poses = self.dynamic[child]
        at = bisect.bisect_left(stamps, stamp)
        if at < len(stamps) and stamps[at] == stamp:
            return poses[at]
        if at == 0 or at == len(stamps) or stamp - stamps[at - 1] > tolerance or stamps[at] - stamp > tolerance:
            return None
        t0, t1 = stamps[at - 1], stamps[at]
        w = (stamp - t0) / (t1 - t0)
        T = np.eye(4)
        T[:3, 3] = (1 - w) * poses[at - 1][:3, 3] + w * poses[at][:3, 3]
        T[:3, :3] = Slerp([t0, t1], Rotation.from_matrix([poses[at - 1][:3, :3], poses[at][:3, :3]]))(stamp).as_matrix()
        return T

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        while (parent := self._parent(chain[-1])) is not None:
            if parent in chain:
                raise DatasetError(f"rosbag2: the transforms have a cycle through '{parent}'")
            chain.append(parent)
        return chain

    def lookup(self, target: str, source: str, stamp: float, tolerance: float) -> np.ndarray | None:
        """T_target_source at ``stamp``; None where a dynamic edge has no transforms around it;
        DatasetError where the two frames are not connected."""
        target, source = target.lstrip("/"), source.lstrip("/")
        up_from_source, up_from_target = self._chain(source), self._chain(target)
        common = next((f for f in up_from_source if f in up_from_target), None)
        if common is None:
            known = sorted(set(self.static) | set(self.dynamic) | {p for p, _ in self.static.values()}
                           | {p for p, _, _ in self.dynamic.values()})
            raise DatasetError(f"rosbag2: no transform chain from '{target}' to '{source}' (frames in the bag: {known})")
        T_common = {}
        for name, chain in (("source", up_from_source), ("target", up_from_target)):
            T = np.eye(4)
            for frame in chain[:chain.index(common)]:
                edge = self._edge(frame, stamp, tolerance)
                if edge is None:
                    return None
                T = edge @ T
            T_common[name] = T  # T_common_<name>
        return np.linalg.inv(T_common["target"]) @ T_common["source"]


@contextmanager
def _open_reader(path: Path):
    """(rosbags Reader, type store) of the bag at ``path``, open for the ``with`` block."""
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # rosbags raises its own ReaderError, and OSError for unreadable files
        raise DatasetError(f"rosbag2: {path} is not a readable ROS 2 bag ({type(exc).__name__}: {exc})") from None
    try:
        yield reader, get_typestore(Stores.LATEST)
    finally:
        reader.close()


class Rosbag2Source(DatasetSource):
    """Frames of a ROS 2 bag: the bag is indexed once (stamps, transforms, camera info) and its
    images are read again, in order, as the frames are delivered."""

    def __init__(self, config: Rosbag2Config):
        self.config = config
        self.path = Path(config.root).expanduser()
        if not self.path.exists():
            raise DatasetError(f"rosbag2: {self.path} does not exist")
        if config.pose_source not in POSE_SOURCES:
            raise ConfigError(f"dataset.pose_source: {config.pose_source!r}; choose one of {', '.join(POSE_SOURCES)}")
        if config.pose_source == "odometry" and not config.odometry_topic:
            raise ConfigError("dataset.odometry_topic: pose_source=odometry needs the topic of the nav_msgs/Odometry messages")
        for key in ("sync_tolerance", "pose_tolerance", "depth_scale"):
            if not getattr(config, key) > 0:
                raise ConfigError(f"dataset.{key} must be > 0, got {getattr(config, key)}")
        pairs = self._index()
        selected = select_frames(len(pairs), config, "dataset 'rosbag2'")
        self.pairs = [pairs[i] for i in selected]
        if not self.pairs:
            raise DatasetError(f"rosbag2: start={config.start}, stride={config.stride} select no frame of the {len(pairs)} in {self.path}")

    def _connections(self, reader) -> dict[str, object]:
        by_topic = {c.topic: c for c in reader.connections}
        needed = [self.config.color_topic, self.config.depth_topic, self.config.camera_info_topic]
        if self.config.pose_source == "odometry":
            needed.append(self.config.odometry_topic)
        missing = [t for t in needed if t not in by_topic]
        if missing:
            listing = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections)
            raise DatasetError(f"rosbag2: {self.path} has no topic {missing} (dataset.*_topic); its topics: {listing}")
        return by_topic

    def _index(self) -> list[tuple[float, float, np.ndarray]]:
        """(colour stamp, depth stamp, T_world_cam) of every colour image with a partner and a pose."""
        cfg = self.config
        with _open_reader(self.path) as (reader, typestore):
            by_topic = self._connections(reader)
            transforms = [by_topic[t] for t in TF_TOPICS if t in by_topic]
            if cfg.pose_source == "odometry":
                transforms = [by_topic[t] for t in TF_TOPICS[1:] if t in by_topic] + [by_topic[cfg.odometry_topic]]
            wanted = [by_topic[cfg.color_topic], by_topic[cfg.depth_topic], by_topic[cfg.camera_info_topic], *transforms]
            buffer, stamps, frame_ids = TransformBuffer(), defaultdict(list), {}
            self.camera_info = None
            for connection, _, raw in reader.messages(connections=wanted):
                message = typestore.deserialize_cdr(raw, connection.msgtype)
                topic = connection.topic
                if topic in (cfg.color_topic, cfg.depth_topic):
                    stamps[topic].append(_stamp(message.header))
                    frame_ids.setdefault(topic, message.header.frame_id)
                elif topic == cfg.camera_info_topic:
                    if self.camera_info is None:
                        self.camera_info = self._intrinsics(message)
                elif topic == cfg.odometry_topic:
                    pose = message.pose.pose
                    buffer.add(message.header.frame_id, message.child_frame_id, _stamp(message.header),
                               _transform_matrix(pose.position, pose.orientation, f"{topic} at {_stamp(message.header):.9f} s"),
                               static=False)
                else:
                    for tf in message.transforms:
                        buffer.add(tf.header.frame_id, tf.child_frame_id, _stamp(tf.header),
                                   _transform_matrix(tf.transform.translation, tf.transform.rotation,
                                                     f"{topic} {tf.header.frame_id} -> {tf.child_frame_id} at {_stamp(tf.header):.9f} s"),
                                   static=topic == "/tf_static")
        for topic in (cfg.color_topic, cfg.depth_topic):
            if not stamps[topic]:
                raise DatasetError(f"rosbag2: {self.path} has no messages on {topic}")
        if self.camera_info is None:
            raise DatasetError(f"rosbag2: {self.path} has no messages on {cfg.camera_info_topic}")
        color_frame, depth_frame = frame_ids[cfg.color_topic], frame_ids[cfg.depth_topic]
        if color_frame and depth_frame and color_frame != depth_frame:
            raise DatasetError(f"rosbag2: depth ({cfg.depth_topic}) is in frame '{depth_frame}' but colour in '{color_frame}': "
                               "record the depth registered to the colour camera (e.g. the RealSense driver's "
                               "aligned_depth_to_color topic)")
        camera_frame = cfg.camera_frame or color_frame
        if not camera_frame:
            raise ConfigError("dataset.camera_frame: the colour images have no header.frame_id; name the camera's optical frame")
        depth_stamps = sorted(stamps[cfg.depth_topic])
        pairs, unpaired, no_pose = [], 0, 0
        for stamp in sorted(set(stamps[cfg.color_topic])):  # a stamp sent twice is one frame
            at = bisect.bisect_left(depth_stamps, stamp)
            near = [s for s in depth_stamps[max(at - 1, 0):at + 1] if abs(s - stamp) <= cfg.sync_tolerance]
            if not near:
                unpaired += 1
                continue
            T = buffer.lookup(cfg.world_frame, camera_frame, stamp, cfg.pose_tolerance)
            if T is None:
                no_pose += 1
                continue
            pairs.append((stamp, min(near, key=lambda s: abs(s - stamp)), T))
        if unpaired or no_pose:
            log.warning("rosbag2: dropped %d colour images without a depth image within %g s and %d without a pose "
                        "(%s -> %s within %g s)", unpaired, cfg.sync_tolerance, no_pose, cfg.world_frame, camera_frame,
                        cfg.pose_tolerance)
        if not pairs:
            raise DatasetError(f"rosbag2: no colour image of {self.path} has both a depth partner and a pose "
                               f"({unpaired} without depth, {no_pose} without a pose)")
        return pairs

    def _intrinsics(self, info) -> tuple[np.ndarray, int, int]:
        K = np.asarray(info.k, np.float64).reshape(3, 3)
        distortion = np.asarray(info.d, np.float64)
        if np.any(distortion != 0):
            raise DatasetError(f"rosbag2: {self.config.camera_info_topic} has distortion {distortion.tolist()} "
                               f"({info.distortion_model}); record rectified images (image_proc) with zero coefficients")
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise DatasetError(f"rosbag2: {self.config.camera_info_topic}: unusable K {K.tolist()}")
        return K, int(info.width), int(info.height)

    def __len__(self) -> int:
        return len(self.pairs)

    def __iter__(self) -> Iterator[Frame]:
        cfg = self.config
        wanted_color = {p[0]: i for i, p in enumerate(self.pairs)}
        wanted_depth = defaultdict(list)
        for i, (_, depth_stamp, _) in enumerate(self.pairs):
            wanted_depth[depth_stamp].append(i)
        colors, depths, next_index = {}, {}, 0
        with _open_reader(self.path) as (reader, typestore):
            by_topic = self._connections(reader)
            for connection, _, raw in reader.messages(connections=[by_topic[cfg.color_topic], by_topic[cfg.depth_topic]]):
                message = typestore.deserialize_cdr(raw, connection.msgtype)
                stamp = _stamp(message.header)
                if connection.topic == cfg.color_topic and stamp in wanted_color:
                    colors[wanted_color[stamp]] = self._color(message, connection.msgtype)
                elif connection.topic == cfg.depth_topic and stamp in wanted_depth:
                    depth = self._depth(message, connection.msgtype)
                    for i in wanted_depth[stamp]:
                        depths[i] = depth
                while next_index in colors and next_index in depths:  # deliver in stream order, holding only what waits
                    yield self._frame(next_index, colors.pop(next_index), depths.pop(next_index))
                    next_index += 1
        if next_index != len(self.pairs):
            raise DatasetError(f"rosbag2: {self.path} changed while it was read ({next_index} of {len(self.pairs)} frames)")

    def _frame(self, index: int, rgb: np.ndarray, depth: np.ndarray) -> Frame:
        stamp, _, T = self.pairs[index]
        K_color, width, height = self.camera_info
        if rgb.shape[:2] != (height, width):
            raise DatasetError(f"rosbag2: colour image at {stamp:.9f} s is {rgb.shape[1]}x{rgb.shape[0]} but "
                               f"{self.config.camera_info_topic} is for {width}x{height}")
        rgb, K = color_at_depth_resolution(rgb, K_color, depth.shape)
        rgb, depth, K, _ = apply_resize_and_trunc(rgb, depth, K, self.config, [])
        return Frame(index=index, timestamp=stamp, rgb=np.clip(rgb, 0.0, 1.0).astype(np.float32),
                     depth=depth.astype(np.float32), K=K, T_world_cam=T)

    def _color(self, message, msgtype: str) -> np.ndarray:
        """float32 [H, W, 3] RGB in [0, 1]."""
        if msgtype.endswith("CompressedImage"):
            image = cv2.imdecode(np.asarray(message.data, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise DatasetError(f"rosbag2: {self.config.color_topic}: undecodable {message.format!r} image at {_stamp(message.header):.9f} s")
            return cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / np.float32(255)
        if message.encoding not in COLOR_ENCODINGS:
            raise DatasetError(f"rosbag2: {self.config.color_topic}: encoding {message.encoding!r} is not read "
                               f"(colour encodings: {', '.join(COLOR_ENCODINGS)})")
        channels, conversion = COLOR_ENCODINGS[message.encoding]
        image = _pixels(message, np.dtype(np.uint8), channels, self.config.color_topic)
        if conversion is not None:
            image = cv2.cvtColor(image, conversion)
        return image.astype(np.float32) / np.float32(255)

    def _depth(self, message, msgtype: str) -> np.ndarray:
        """float32 [H, W] metres, 0 where there is no measurement."""
        topic = self.config.depth_topic
        if msgtype.endswith("CompressedImage"):
            return self._compressed_depth(message)
        if message.encoding in ("16UC1", "mono16"):
            raw = _pixels(message, np.dtype(">u2" if message.is_bigendian else "<u2"), 1, topic)
            return raw.astype(np.float32) / np.float32(self.config.depth_scale)
        if message.encoding == "32FC1":
            metres = _pixels(message, np.dtype(">f4" if message.is_bigendian else "<f4"), 1, topic).astype(np.float32)
            return np.where(np.isfinite(metres) & (metres > 0), metres, np.float32(0))
        raise DatasetError(f"rosbag2: {topic}: depth encoding {message.encoding!r} is not read (16UC1, mono16, 32FC1)")


    def _compressed_depth(self, message) -> np.ndarray:
        """compressed_depth_image_transport's messages: a 12-byte header (format, then the two float32
        quantisation parameters A, B), then a PNG: 16UC1 in raw units, or for 32FC1 quantised inverse
        depth q = A / depth + B (0: none)."""
        topic, stamp = self.config.depth_topic, _stamp(message.header)
        encoding, _, compression = (part.strip() for part in message.format.partition(";"))
        if not compression.startswith("compressedDepth") or encoding not in ("16UC1", "32FC1"):
            raise DatasetError(f"rosbag2: {topic}: compressed depth must be 16UC1 or 32FC1 in compressedDepth PNG form, "
                               f"got {message.format!r}")
        data = np.asarray(message.data, np.uint8)
        raw = cv2.imdecode(data[COMPRESSED_DEPTH_HEADER:], cv2.IMREAD_UNCHANGED) if data.size > COMPRESSED_DEPTH_HEADER else None
        if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
            raise DatasetError(f"rosbag2: {topic}: the compressedDepth image at {stamp:.9f} s is not a 16-bit PNG "
                               f"(format {message.format!r}; RVL compression is not read)")
        if encoding == "16UC1":
            return raw.astype(np.float32) / np.float32(self.config.depth_scale)
        quant_a, quant_b = np.frombuffer(data[4:COMPRESSED_DEPTH_HEADER].tobytes(), "<f4")
        q = raw.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            metres = np.float32(quant_a) / (q - np.float32(quant_b))
        return np.where((raw > 0) & np.isfinite(metres) & (metres > 0), metres, np.float32(0)).astype(np.float32)


def _pixels(message, dtype: np.dtype, channels: int, topic: str) -> np.ndarray:
    """The image of a sensor_msgs/Image, rows of ``step`` bytes cut to ``width`` pixels."""
    row_bytes = message.width * channels * dtype.itemsize
    data = np.asarray(message.data, np.uint8)
    if message.step < row_bytes or data.size < message.step * message.height:
        raise DatasetError(f"rosbag2: {topic}: image at {_stamp(message.header):.9f} s has {data.size} bytes for "
                           f"{message.height} rows of step {message.step} ({message.width} x {channels} x {dtype.itemsize} bytes a row)")
    rows = data[:message.step * message.height].reshape(message.height, message.step)[:, :row_bytes]
    image = np.ascontiguousarray(rows).view(dtype).reshape(message.height, message.width, channels)
    return image[:, :, 0] if channels == 1 else image


@hookimpl
def omnimap_dataset_sources():
    return [PluginSpec("rosbag2", Rosbag2Source, Rosbag2Config, "ROS 2 bag: colour, depth, camera info, poses from /tf or odometry")]
