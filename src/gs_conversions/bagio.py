"""rosbag2 bags of rig sequences (mcap or sqlite3), written and read with `rosbags`.

A bag holds what a real rig's drivers publish, under the standard type names, so that
`ros2 bag info/play` read it as well:

    <prefix>/<cam>/color/image_raw      sensor_msgs/msg/Image (rgb8)
    <prefix>/<cam>/depth/image_rect_raw sensor_msgs/msg/Image (16UC1, mm, registered to colour)
    <prefix>/<cam>/color/camera_info    sensor_msgs/msg/CameraInfo
    <prefix>/motor/joint_states         sensor_msgs/msg/JointState (joint "rig_motor", rad)
    /tf_static                          tf2_msgs/msg/TFMessage (rig_base -> cam_<name>)
    /tf                                 tf2_msgs/msg/TFMessage (odom -> rig_mount: the base odometry
                                        during the turn, where the sequence has it; a survey's prior)
    <prefix>/calibration                std_msgs/msg/String (the rig.yaml text; once)
    <prefix>/ground_truth               geometry_msgs/msg/PoseStamped (map <- rig_base; simulated data)
"""
from __future__ import annotations

import logging
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapWriter

from gs_core.frames import RigFrameData
from gs_core.rig import CalibrationError, Rig
from gs_core.sources import FrameSource
from gs_core.sync import FrameAssembler

from . import rosmsg
from .mcap_records import MCAP_MAGIC, seal_chunk_crcs
from .image_transport import COMPRESSED_IMAGE_TYPE, image_to_numpy
from .names import (CAMERA_INFO_TYPE, IMAGE_TYPE, JOINT_STATE_TYPE, MOUNT_FRAME, ODOM_FRAME, RIG_FRAME, STRING_TYPE,
                    TF_MESSAGE_TYPE, TF_STATIC_TOPIC, TF_TOPIC, RigTopics, camera_frame)
from .static_tree import lookup_static
from .topic_map import TopicMap, TopicMapError
from .undistort import DistortionError, undistorter_for

log = logging.getLogger("rigsplat.bag")


class BagError(ValueError):
    """A bag that cannot be read or written; the message names the bag."""


def _latched_qos() -> list:
    """rosbag2's offered-QoS record for a transient-local (latched) publisher."""
    never = QosTime(sec=0x7FFFFFFF, nsec=0xFFFFFFFF)
    return [Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
                durability=QosDurability.TRANSIENT_LOCAL, deadline=never, lifespan=never,
                liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=never,
                avoid_ros_namespace_conventions=False)]


class SealedWriter(Writer):
    """A rosbag2 writer whose mcap chunks carry their CRC (rosbags writes 0, no check)."""

    def close(self) -> None:
        super().close()
        if self.storage_plugin == StoragePlugin.MCAP:
            for mcap in sorted(self.path.glob("*.mcap")):
                seal_chunk_crcs(mcap)


def hand_to_os(writer: Writer) -> None:
    """Everything `writer` was given, in the file: an mcap writer holds messages in memory
    until a chunk of 1 MiB is full, so a process killed before then loses them. Each call
    closes a chunk (what `rigsplat bag reindex` recovers whole); the OS's cache survives the
    process, not the machine."""
    storage = writer.storage
    if isinstance(storage, McapWriter):
        if storage.chunk.bio.tell():
            storage.close_chunk()
        storage.bio.flush()


def new_writer(path: str | Path, storage: str = "mcap", compress: bool = True) -> Writer:
    """An unopened rosbag2 writer for a new bag (what write_bag, the recorder, reindex and
    the spool share)."""
    path = Path(path)
    if path.exists():
        raise BagError(f"{path}: already exists")
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}.get(storage)
    if plugin is None:
        raise BagError(f"{path}: unknown storage {storage!r} (mcap or sqlite3)")
    writer = SealedWriter(path, version=9, storage_plugin=plugin)
    if plugin == StoragePlugin.MCAP and compress:
        # zstd-compressed chunks inside the mcap: every mcap reader decompresses them.
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    return writer


def write_bag(path: str | Path, rig: Rig, frames: Iterable[RigFrameData], storage: str = "mcap",
              topics: RigTopics = RigTopics(), encoder_readings: int = 0,
              T_odom_mount: np.ndarray | None = None) -> int:
    """Write a rig sequence as a bag; returns the number of frames written. T_odom_mount: the
    base odometry's pose of the mount, on /tf at the first frame's stamp.

    encoder_readings 0: one JointState per frame, at the frame's stamp (a triggered encoder).
    N > 0: N a frame period, at (j + 0.5) / N of the period after each frame (j < N), none at
    an image's stamp, their angles between the frames' readings: a free-running encoder, whose
    reading at an image's time has to be interpolated."""
    if encoder_readings < 0:
        raise ValueError(f"encoder_readings must be 0 or more, got {encoder_readings}")
    store = rosmsg.typestore()
    count = 0
    with new_writer(path, storage) as writer:
        def connect(topic, typename, latched=False):
            return writer.add_connection(topic, typename, typestore=store,
                                         offered_qos_profiles=_latched_qos() if latched else ())
        description = rosmsg.rig_description(rig, 0, topics)
        connections = {topic: connect(topic, message.__msgtype__, latched=True) for topic, message in description}
        connections.update({topic: connect(topic, typename)
                            for topic, typename in rosmsg.sensor_topic_types(rig, topics).items()})
        if T_odom_mount is not None:
            connections[TF_TOPIC] = connect(TF_TOPIC, TF_MESSAGE_TYPE)

        def write(messages, stamp):
            for topic, message in messages:
                writer.write(connections[topic], _stamp_of(message, stamp), rosmsg.serialize(message))

        previous = None
        for frame in frames:
            stamp = rosmsg.stamp_to_ns(frame.timestamp)
            messages = rosmsg.sensor_messages(frame, rig, topics)
            if encoder_readings:
                messages = [m for m in messages if m[0] != topics.motor]
                if previous is not None:
                    messages = _encoder_between(previous, frame, encoder_readings, topics) + messages
            if count == 0:
                messages = rosmsg.rig_description(rig, stamp, topics) + messages
                if T_odom_mount is not None:
                    messages.append((TF_TOPIC, rosmsg.tf_message([rosmsg.transform_stamped(
                        T_odom_mount, stamp, ODOM_FRAME, MOUNT_FRAME)])))
            write(messages, stamp)
            previous = frame
            count += 1
        if encoder_readings and previous is not None:
            # after the last frame, the readings go on at its rate
            period = 1.0 / max(rig.frame_rate_hz, 1e-9)
            rate = rig.rate_rad_per_s if np.isfinite(previous.motor_angle) else 0.0
            ahead = RigFrameData(previous.index + 1, previous.timestamp + period,
                                 previous.motor_angle + rate * period)
            write(_encoder_between(previous, ahead, encoder_readings, topics), rosmsg.stamp_to_ns(ahead.timestamp))
    return count


def _stamp_of(message, default: int) -> int:
    header = getattr(message, "header", None)
    return rosmsg.header_ns(header) if header is not None else default


def _encoder_between(before: RigFrameData, after: RigFrameData, readings: int,
                     topics: RigTopics) -> list[tuple[str, object]]:
    """The JointStates of a free-running encoder between two frames (linear in time between
    their readings)."""
    t0, t1 = before.timestamp, after.timestamp
    messages = []
    for j in range(readings):
        fraction = (j + 0.5) / readings
        angle = before.motor_angle + fraction * (after.motor_angle - before.motor_angle)
        stamp = rosmsg.stamp_to_ns(t0 + fraction * (t1 - t0))
        messages.append((topics.motor, rosmsg.joint_state(angle, stamp)))
    return messages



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
    """A recorded rig sequence: its rig, its frames, and its raw messages for replay.

    The rig: `calibration` (a rig.yaml's Rig: extrinsics and motor axis; intrinsics from the
    bag's camera_info where it has them), else the bag's own <prefix>/calibration, else
    camera_info and /tf_static (rig_base -> each camera_info's frame, through any chain of
    static transforms). Which topic is which camera: `topic_map`, else the layout found
    (gs_conversions.topic_map). Cameras whose camera_info has a non-zero distortion are
    undistorted (gs_conversions.undistort); their model in `rig` is then pinhole.
    `require_rig=False` opens a bag whose rig cannot be made (`rig` None, `rig_error` why)."""

    def __init__(self, path: str | Path, topics: RigTopics = RigTopics(), tolerance_s: float | None = None,
                 calibration: Rig | None = None, topic_map: TopicMap | None = None, require_rig: bool = True):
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
        self._undistorters: dict = {}
        self.topic_map: TopicMap | None = None
        self.rig_error = ""
        self.assembly_problem: str | None = None      # FrameAssembler.diagnosis() after frames()
        try:
            self.rig = self._read_rig(calibration, topic_map)
        except BagError as exc:
            if require_rig:
                raise
            self.rig, self.rig_error = None, str(exc)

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

    def recorded_qos(self) -> dict[str, tuple[bool, bool]]:
        """{topic: (reliable, latched)} from the connections' offered QoS profiles (what the
        publishers offered when the topic was recorded; topics without profiles are left out):
        a player publishes each as it was published."""
        recorded = {}
        for connection in self._reader.connections:
            profiles = getattr(connection.ext, "offered_qos_profiles", None) or []
            if profiles:
                recorded[connection.topic] = (
                    all(q.reliability == QosReliability.RELIABLE for q in profiles),
                    all(q.durability == QosDurability.TRANSIENT_LOCAL for q in profiles))
        return recorded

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

    def _read_rig(self, calibration: Rig | None, topic_map: TopicMap | None) -> Rig:
        own = None
        if calibration is None:
            text = self._first(self.topics.calibration, STRING_TYPE)
            if text is not None:
                try:
                    own = Rig.from_yaml(text.data, source=f"{self.path}:{self.topics.calibration}")
                except CalibrationError as exc:
                    raise BagError(str(exc)) from exc
        names = (calibration or own).camera_names if (calibration or own) is not None else None
        topic_types = {topic: info.msgtype for topic, info in self._reader.topics.items()}
        try:
            self.topic_map = topic_map or TopicMap.discover(topic_types, names, self.topics, str(self.path))
        except TopicMapError as exc:
            raise BagError(str(exc)) from exc
        missing = [t for t in self.topic_map.image_topics() if t not in topic_types]
        if missing:
            raise BagError(f"{self.path}: no topic(s) {', '.join(missing)} (the topic map's)")
        expected = {topic: IMAGE_TYPE if transport == "raw" else COMPRESSED_IMAGE_TYPE
                    for topic, (_, _, transport) in self.topic_map.image_topics().items()}
        if self.topic_map.motor in topic_types:
            expected[self.topic_map.motor] = JOINT_STATE_TYPE
        wrong = [f"{topic} is {topic_types[topic]}, not {want}" for topic, want in expected.items()
                 if topic_types[topic] != want]
        if wrong:
            raise BagError(f"{self.path}: topic(s) of the wrong type: {'; '.join(wrong)}")
        if own is not None and self.topic_map.layout == "rigsplat":
            rig = own                       # rigsplat's own bag: its calibration is the rig
        else:
            rig = self._rig_from_camera_topics(calibration or own)
        models = []
        for cam in rig.cameras:
            try:
                undistorter = undistorter_for(cam)
            except DistortionError as exc:
                raise BagError(f"{self.path}: {exc}") from exc
            if undistorter is not None:
                self._undistorters[cam.name] = undistorter
                cam = undistorter.camera
            models.append(cam)
        return replace(rig, cameras=tuple(models))

    def _static_transforms(self) -> dict[str, tuple[str, np.ndarray]]:
        """child frame -> (parent frame, T_parent_child) of every /tf_static message."""
        tree = {}
        for topic, typename, log_ns, data in self.raw_messages([TF_STATIC_TOPIC]):
            for transform in self.decode(topic, typename, log_ns, data).transforms:
                try:
                    tree[transform.child_frame_id] = (transform.header.frame_id,
                                                      rosmsg.transform_from_msg(transform.transform))
                except rosmsg.MessageError as exc:
                    raise BagError(f"{self.path}: {TF_STATIC_TOPIC} {transform.header.frame_id} -> "
                                   f"{transform.child_frame_id}: {exc}") from exc
        return tree

    def base_odometry(self) -> np.ndarray | None:
        """T_odom_mount from /tf (through /tf_static where the odometry names another frame
        that the mount hangs below, as odom -> base_link -> rig_mount), at the last stamp not
        after the first image's (the base stands still through a turn); None without it."""
        first = next(self.raw_messages([self.topic_map.cameras[self.rig.camera_names[0]].color]), None)
        start = None if first is None else rosmsg.header_ns(self.decode(*first).header)
        moving: dict[str, tuple[int, tuple[str, np.ndarray]]] = {}
        for topic, typename, log_ns, data in self.raw_messages([TF_TOPIC]):
            for transform in self.decode(topic, typename, log_ns, data).transforms:
                stamp = rosmsg.header_ns(transform.header)
                held = moving.get(transform.child_frame_id)
                if held is not None and not _nearer_the_start(stamp, held[0], start):
                    continue
                try:
                    moving[transform.child_frame_id] = (stamp, (transform.header.frame_id,
                                                                rosmsg.transform_from_msg(transform.transform)))
                except rosmsg.MessageError as exc:
                    raise BagError(f"{self.path}: {TF_TOPIC} {transform.header.frame_id} -> "
                                   f"{transform.child_frame_id}: {exc}") from exc
        if not moving:
            return None
        tree = self._static_transforms() | {child: link for child, (_, link) in moving.items()}
        return lookup_static(tree, ODOM_FRAME, MOUNT_FRAME)

    def _rig_from_camera_topics(self, calibration: Rig | None) -> Rig:
        """Intrinsics from camera_info (the calibration's where the bag has none); extrinsics
        and motor axis from the calibration, else from /tf_static and a vertical axis through
        the base origin."""
        tree = None if calibration is not None else self._static_transforms()
        models = []
        for name, cam_topics in self.topic_map.cameras.items():
            info = self._first(cam_topics.info, CAMERA_INFO_TYPE) if cam_topics.info in self._reader.topics else None
            if calibration is not None:
                reference = calibration.camera(name)
                if info is None:
                    models.append(reference)
                    continue
                extrinsic = reference.T_base_cam
            else:
                if info is None:
                    raise BagError(f"{self.path}: no {cam_topics.info} and no calibration: give --calibration "
                                   f"rig.yaml")
                frame = str(info.header.frame_id) or camera_frame(name)
                extrinsic = lookup_static(tree, RIG_FRAME, frame)
                if extrinsic is None:
                    raise BagError(f"{self.path}: {TF_STATIC_TOPIC} has no transform {RIG_FRAME} -> {frame} "
                                   f"(camera {name}); give --calibration rig.yaml (extrinsics and motor axis)")
            try:
                model = rosmsg.camera_model_from_info(info, name, extrinsic)
            except rosmsg.MessageError as exc:
                raise BagError(f"{self.path}: {cam_topics.info}: {exc}") from exc
            models.append(model if calibration is None else model.with_corrections_of(reference))
        if calibration is not None:
            return replace(calibration, cameras=tuple(models))
        return Rig(tuple(models), name=self.path.stem)

    def frames(self) -> Iterator[RigFrameData]:
        """Frames assembled from the camera topics; incomplete ones, and JointStates without the
        motor joint, are counted in `drops`."""
        if self.rig is None:
            raise BagError(self.rig_error)
        names = self.rig.camera_names
        assembler = FrameAssembler(names, tolerance_s=self.tolerance_s, reference=self.rig.middle_camera,
                                   nominal_period_s=1.0 / self.rig.frame_rate_hz,
                                   time_offsets_s=self.rig.time_offsets_s)
        for cam in self.rig.cameras:
            assembler.set_camera_size(cam.name, cam.height, cam.width)
        image_topics = self.topic_map.image_topics()
        motor, joint = self.topic_map.motor, self.topic_map.motor_joint
        truth: dict[int, np.ndarray] = {}
        pending: list = []
        index = 0
        wanted = list(image_topics) + [t for t in (motor, self.topics.ground_truth) if t]
        for topic, typename, log_ns, data in self.raw_messages(wanted):
            msg = self.decode(topic, typename, log_ns, data)
            if topic == motor:
                if joint in msg.name and list(msg.name).index(joint) < len(msg.position):
                    assembler.add_motor(rosmsg.header_ns(msg.header), float(msg.position[list(msg.name).index(
                        joint)]))
                else:
                    self.drops["no_motor_joint"] += 1
                continue
            if topic == self.topics.ground_truth:
                truth[rosmsg.header_ns(msg.header)] = rosmsg.pose_from_msg(msg.pose)
                continue
            camera, kind, transport = image_topics[topic]
            try:
                pixels = image_to_numpy(msg, kind, transport)
            except rosmsg.MessageError as exc:
                self.drops[exc.reason] += 1
                continue
            if camera in self._undistorters:
                pixels = self._undistorters[camera].image(kind, pixels)
            pending += assembler.add_image(camera, kind, rosmsg.header_ns(msg.header), pixels)
            # Ground truth may be logged after its frame's images: hold one frame back.
            while len(pending) > 1:
                yield self._frame(pending.pop(0), index, truth)
                index += 1
        pending += assembler.finish()
        for assembled in pending:
            yield self._frame(assembled, index, truth)
            index += 1
        self.drops.update(assembler.drops)
        self.assembly_problem = assembler.diagnosis()
        if self.assembly_problem and index == 0:
            raise BagError(f"{self.path}: no rig frame assembled: {self.assembly_problem}")
        if self.assembly_problem:
            log.warning("%s: %s", self.path, self.assembly_problem)

    def _frame(self, assembled, index: int, truth: dict[int, np.ndarray]) -> RigFrameData:
        gt = truth.get(assembled.stamp_ns)
        return RigFrameData(index, assembled.stamp_ns * 1e-9, assembled.motor_angle, assembled.images, gt)


def _nearer_the_start(stamp: int, held: int, start: int | None) -> bool:
    """Whether a transform at `stamp` replaces one held at `held`: the last not after the
    start, else the first after it (the last of all without a start)."""
    if start is None:
        return stamp >= held
    if stamp <= start:
        return held > start or stamp >= held
    return held > start and stamp < held


def bag_source(path: str | Path, calibration: Rig | None = None, topic_map: TopicMap | None = None) -> FrameSource:
    """A rosbag2 bag of a rig sequence as a frame source."""
    bag = RigBag(path, calibration=calibration, topic_map=topic_map)

    def frames() -> Iterator[RigFrameData]:
        yield from bag.frames()

    first = bag.topic_map.cameras[bag.rig.camera_names[0]].color
    count = bag.topic_summary().get(first, (None, None))[1]
    return FrameSource(bag.rig, frames, count, f"bag {path}", bag.base_odometry())
