"""rosbag2 bags of rig sequences (mcap or sqlite3), written and read with `rosbags`.

A bag holds what a real rig's drivers publish, under the standard type names, so that
`ros2 bag info/play` read it as well:

    <prefix>/<cam>/color/image_raw      sensor_msgs/msg/Image (rgb8)
    <prefix>/<cam>/depth/image_rect_raw sensor_msgs/msg/Image (16UC1, mm, registered to colour)
    <prefix>/<cam>/color/camera_info    sensor_msgs/msg/CameraInfo
    <prefix>/motor/joint_states         sensor_msgs/msg/JointState (joint "rig_motor", rad)
    /tf_static                          tf2_msgs/msg/TFMessage (rig_base -> cam_<name>)
    <prefix>/calibration                std_msgs/msg/String (the rig.yaml text; once)
    <prefix>/ground_truth               geometry_msgs/msg/PoseStamped (map <- rig_base; simulated data)
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer

from . import rosmsg
from .frames import RigFrameData
from .rig import CalibrationError, Rig
from .sync import FrameAssembler

DEFAULT_PREFIX = "/rig"
TF_STATIC_TOPIC = "/tf_static"


class BagError(ValueError):
    """A bag that cannot be read or written; the message names the bag."""


@dataclass(frozen=True)
class RigTopics:
    prefix: str = DEFAULT_PREFIX

    def color(self, camera: str) -> str:
        return f"{self.prefix}/{camera}/color/image_raw"

    def depth(self, camera: str) -> str:
        return f"{self.prefix}/{camera}/depth/image_rect_raw"

    def info(self, camera: str) -> str:
        return f"{self.prefix}/{camera}/color/camera_info"

    @property
    def motor(self) -> str:
        return f"{self.prefix}/motor/joint_states"

    @property
    def calibration(self) -> str:
        return f"{self.prefix}/calibration"

    @property
    def ground_truth(self) -> str:
        return f"{self.prefix}/ground_truth"

    @property
    def frame(self) -> str:
        return f"{self.prefix}/frame"


def _latched_qos() -> list:
    """rosbag2's offered-QoS record for a transient-local (latched) publisher."""
    never = QosTime(sec=0x7FFFFFFF, nsec=0xFFFFFFFF)
    return [Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
                durability=QosDurability.TRANSIENT_LOCAL, deadline=never, lifespan=never,
                liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=never,
                avoid_ros_namespace_conventions=False)]


def new_writer(path: str | Path, storage: str = "mcap") -> Writer:
    """An unopened rosbag2 writer for a new bag (what write_bag, the recorder and reindex share)."""
    path = Path(path)
    if path.exists():
        raise BagError(f"{path}: already exists")
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}.get(storage)
    if plugin is None:
        raise BagError(f"{path}: unknown storage {storage!r} (mcap or sqlite3)")
    writer = Writer(path, version=9, storage_plugin=plugin)
    if plugin == StoragePlugin.MCAP:
        # zstd-compressed chunks inside the mcap: every mcap reader decompresses them.
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    return writer


def write_bag(path: str | Path, rig: Rig, frames: Iterable[RigFrameData], storage: str = "mcap",
              topics: RigTopics = RigTopics()) -> int:
    """Write a rig sequence as a bag; returns the number of frames written."""
    store = rosmsg.typestore()
    count = 0
    with new_writer(path, storage) as writer:
        def connect(topic, typename, latched=False):
            return writer.add_connection(topic, typename, typestore=store,
                                         offered_qos_profiles=_latched_qos() if latched else ())
        tf_static = connect(TF_STATIC_TOPIC, rosmsg.TF_MESSAGE, latched=True)
        calibration = connect(topics.calibration, rosmsg.STRING, latched=True)
        motor = connect(topics.motor, rosmsg.JOINT_STATE)
        truth = connect(topics.ground_truth, rosmsg.POSE_STAMPED)
        cams = {cam.name: (connect(topics.info(cam.name), rosmsg.CAMERA_INFO),
                           connect(topics.color(cam.name), rosmsg.IMAGE),
                           connect(topics.depth(cam.name), rosmsg.IMAGE)) for cam in rig.cameras}
        for frame in frames:
            stamp = rosmsg.stamp_to_ns(frame.timestamp)
            if count == 0:
                writer.write(tf_static, stamp, rosmsg.serialize(rosmsg.rig_static_tf(rig, stamp), rosmsg.TF_MESSAGE))
                writer.write(calibration, stamp, rosmsg.serialize(rosmsg.string_msg(rig.to_yaml()), rosmsg.STRING))
            writer.write(motor, stamp, rosmsg.serialize(rosmsg.joint_state(frame.motor_angle, stamp),
                                                        rosmsg.JOINT_STATE))
            if frame.T_world_rig_gt is not None:
                writer.write(truth, stamp, rosmsg.serialize(rosmsg.pose_stamped(frame.T_world_rig_gt, stamp),
                                                            rosmsg.POSE_STAMPED))
            for cam in rig.cameras:
                info_conn, color_conn, depth_conn = cams[cam.name]
                frame_id = rosmsg.camera_frame(cam.name)
                image = frame.images[cam.name]
                writer.write(info_conn, stamp, rosmsg.serialize(rosmsg.camera_info(cam, stamp, frame_id),
                                                                rosmsg.CAMERA_INFO))
                writer.write(color_conn, stamp, rosmsg.serialize(rosmsg.color_image(image.rgb, stamp, frame_id),
                                                                 rosmsg.IMAGE))
                writer.write(depth_conn, stamp, rosmsg.serialize(rosmsg.depth_image(image.depth, stamp, frame_id),
                                                                 rosmsg.IMAGE))
            count += 1
    return count


MCAP_MAGIC = b"\x89MCAP0\r\n"


def unfinished_recording(path: Path) -> str | None:
    """Why `path` looks like what a killed recorder leaves (an mcap without metadata.yaml,
    or one without its closing summary), or None."""
    if not path.is_dir():
        return None
    mcaps = sorted(path.glob("*.mcap"))
    if not mcaps:
        return None
    if not (path / "metadata.yaml").exists():
        return "no metadata.yaml next to " + ", ".join(p.name for p in mcaps) + " (a recording that did not finish?)"
    for mcap in mcaps:
        with open(mcap, "rb") as stream:
            size = stream.seek(0, 2)
            stream.seek(max(0, size - len(MCAP_MAGIC)))
            if size < 2 * len(MCAP_MAGIC) or stream.read() != MCAP_MAGIC:
                return f"{mcap.name} has no closing summary (a recording that did not finish?)"
    return None


class RigBag:
    """A recorded rig sequence: its rig, its frames, and its raw messages for replay."""

    def __init__(self, path: str | Path, topics: RigTopics = RigTopics(), tolerance_s: float = 0.005):
        self.path = Path(path)
        self.topics = topics
        self.tolerance_s = tolerance_s
        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag")
        unfinished = unfinished_recording(self.path)
        if unfinished:
            raise BagError(f"{self.path}: {unfinished}; run `rigsplat bag reindex {self.path}`")
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as exc:   # rosbags raises several types for damaged files
            raise BagError(f"{self.path}: not a readable rosbag2 bag ({type(exc).__name__}: {exc})") from exc
        self.drops: Counter[str] = Counter()
        self.rig = self._read_rig()

    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> "RigBag":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def duration_s(self) -> float:
        return self._reader.duration * 1e-9

    @property
    def message_count(self) -> int:
        return self._reader.message_count

    def topic_summary(self) -> dict[str, tuple[str, int]]:
        return {topic: (info.msgtype, info.msgcount) for topic, info in self._reader.topics.items()}

    def _connections(self, *topics: str):
        return [c for c in self._reader.connections if c.topic in topics]

    def raw_messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, type, log time ns, CDR bytes) in log-time order; damage raises BagError."""
        connections = self._reader.connections if topics is None else self._connections(*topics)
        if not connections:       # rosbags reads every connection when given none
            return
        try:
            for connection, timestamp, data in self._reader.messages(connections=connections):
                yield connection.topic, connection.msgtype, timestamp, data
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f"{self.path}: damaged while reading ({type(exc).__name__}: {exc})") from exc

    def decode(self, topic: str, typename: str, log_ns: int, data: bytes | memoryview):
        """One recorded message, deserialised; a message that does not decode raises a
        BagError naming the bag, the topic and the message's log time."""
        try:
            return rosmsg.deserialize(data, typename)
        except Exception as exc:   # rosbags raises SerdeError, struct.error, IndexError... on bad CDR
            raise BagError(f"{self.path}: the {topic} message logged at {log_ns * 1e-9:.6f} s "
                           f"({len(data)} bytes) does not decode as {typename} "
                           f"({type(exc).__name__}: {exc})") from exc

    def _first(self, topic: str, typename: str):
        for _, _, log_ns, data in self.raw_messages([topic]):
            return self.decode(topic, typename, log_ns, data)
        return None

    def _read_rig(self) -> Rig:
        calibration = self._first(self.topics.calibration, rosmsg.STRING)
        if calibration is not None:
            try:
                return Rig.from_yaml(calibration.data, source=f"{self.path}:{self.topics.calibration}")
            except CalibrationError as exc:
                raise BagError(str(exc)) from exc
        return self._rig_from_camera_topics()

    def _rig_from_camera_topics(self) -> Rig:
        """A bag recorded from a real rig without our calibration topic: intrinsics from
        camera_info, extrinsics from /tf_static, a vertical motor axis through the base origin."""
        static = self._first(TF_STATIC_TOPIC, rosmsg.TF_MESSAGE)
        extrinsics = {}
        if static is not None:
            for transform in static.transforms:
                extrinsics[transform.child_frame_id] = rosmsg.transform_from_msg(transform.transform)
        models = []
        info_topics = sorted(t for t in self._reader.topics if t.startswith(self.topics.prefix + "/")
                             and t.endswith("/color/camera_info"))
        if not info_topics:
            raise BagError(f"{self.path}: no {self.topics.prefix}/<camera>/color/camera_info topics and no "
                           f"{self.topics.calibration}: not a rig bag")
        for topic in info_topics:
            name = topic[len(self.topics.prefix) + 1:].split("/")[0]
            info = self._first(topic, rosmsg.CAMERA_INFO)
            frame = rosmsg.camera_frame(name)
            if frame not in extrinsics:
                raise BagError(f"{self.path}: {TF_STATIC_TOPIC} has no transform rig_base -> {frame}")
            models.append(rosmsg.camera_model_from_info(info, name, extrinsics[frame]))
        return Rig(tuple(models), name=self.path.stem)

    def frames(self) -> Iterator[RigFrameData]:
        """Frames assembled from the camera topics; incomplete ones are counted in `drops`."""
        names = self.rig.camera_names
        assembler = FrameAssembler(names, tolerance_s=self.tolerance_s)
        for cam in self.rig.cameras:
            assembler.set_camera_size(cam.name, cam.height, cam.width)
        image_topics = {}
        for name in names:
            image_topics[self.topics.color(name)] = (name, "color")
            image_topics[self.topics.depth(name)] = (name, "depth")
        truth: dict[int, np.ndarray] = {}
        pending: list = []
        index = 0
        wanted = list(image_topics) + [self.topics.motor, self.topics.ground_truth]
        for topic, typename, log_ns, data in self.raw_messages(wanted):
            msg = self.decode(topic, typename, log_ns, data)
            if topic == self.topics.motor:
                if rosmsg.MOTOR_JOINT in msg.name:
                    assembler.add_motor(rosmsg.header_ns(msg.header), float(msg.position[list(msg.name).index(
                        rosmsg.MOTOR_JOINT)]))
                continue
            if topic == self.topics.ground_truth:
                truth[rosmsg.header_ns(msg.header)] = rosmsg.pose_from_msg(msg.pose)
                continue
            camera, kind = image_topics[topic]
            try:
                pixels = rosmsg.color_to_numpy(msg) if kind == "color" else rosmsg.depth_to_numpy(msg)
            except rosmsg.MessageError as exc:
                self.drops[exc.reason] += 1
                continue
            pending += assembler.add_image(camera, kind, rosmsg.header_ns(msg.header), pixels)
            # Ground truth may be logged after its frame's images: hold one frame back.
            while len(pending) > 1:
                yield self._frame(pending.pop(0), index, truth)
                index += 1
        for assembled in pending:
            yield self._frame(assembled, index, truth)
            index += 1
        self.drops.update(assembler.drops)

    def _frame(self, assembled, index: int, truth: dict[int, np.ndarray]) -> RigFrameData:
        gt = truth.get(assembled.stamp_ns)
        return RigFrameData(index, assembled.stamp_ns * 1e-9, assembled.motor_angle, assembled.images, gt)
