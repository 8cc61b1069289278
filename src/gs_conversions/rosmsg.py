"""ROS 2 messages without a ROS runtime: build, serialise and parse them with `rosbags`.

One message layer serves the bags, the nodes and the tests: nodes publish the CDR bytes
made here (rclpy publishes bytes as they are) and take raw CDR from their subscriptions,
so images go from numpy to the wire and back without per-element conversion, and this
package (like the ROS-free core it converts) stays importable where rclpy is not installed.
Standard types are used wherever one fits (REP-118 depth: 16UC1 millimetres or 32FC1
metres). Names of types, topics and frames: gs_conversions.names.
"""
from __future__ import annotations

import dataclasses

import sys
from functools import lru_cache
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

from gs_core.frames import CameraImage, ImageTime, RigFrameData
from gs_core.geometry import make_transform, quaternion_to_matrix, transform_to_pose
from gs_core.image_time import depth_in_color_view, image_times
from gs_core.rig import MAX_IMAGE_SIDE, CameraModel, Rig

from .authentication import TAG_BYTES
from .names import (CAMERA_INFO_TYPE, CLOCK_TYPE, DIAGNOSTIC_ARRAY_TYPE, FRAME_ACK_TYPE, IMAGE_TYPE, JOINT_STATE_TYPE,
                    MOTOR_JOINT, ODOMETRY_TYPE, PATH_TYPE, POSE_STAMPED_TYPE, POSE_TYPE, RIG_CAMERA_TYPE, RIG_FRAME,
                    RIG_FRAME_TYPE, STRING_TYPE, TF_MESSAGE_TYPE, TF_STATIC_TOPIC, WORLD_FRAME, RigTopics,
                    camera_frame)

COLOR_ENCODINGS = {"rgb8": (3, False), "bgr8": (3, True), "rgba8": (4, False), "bgra8": (4, True)}
DEPTH_ENCODINGS = {"16UC1": np.dtype("<u2"), "mono16": np.dtype("<u2"), "32FC1": np.dtype("<f4")}
# A pose further than this from the map origin is garbage, not a rig in a building.
MAX_POSITION_M = 1e4
# A unit quaternion after float32 rounding and a few compositions; (1e-6, 0, 0, 0) is not one.
QUATERNION_NORM_TOLERANCE = 1e-3
# An image exposed further than this from its frame's stamp is not of that frame (half a
# period of a 1 Hz camera).
MAX_IMAGE_OFFSET_NS = 500_000_000


class MessageError(ValueError):
    """A message that cannot be used; `reason` is a short counter key, the text says why."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def _interface_dirs() -> list[Path]:
    repo = Path(__file__).resolve().parents[2] / "ros_ws" / "src"
    return [repo, Path(sys.prefix) / "share"]


@lru_cache(maxsize=1)
def typestore():
    """ROS 2 Jazzy's standard types plus rigsplat's gs_interfaces."""
    store = get_typestore(Stores.ROS2_JAZZY)
    for root in _interface_dirs():
        msg_dir = root / "gs_interfaces" / "msg"
        if msg_dir.is_dir():
            types = {}
            for path in sorted(msg_dir.glob("*.msg")):
                types.update(get_types_from_msg(path.read_text(), f"gs_interfaces/msg/{path.stem}"))
            store.register(types)
            return store
    raise FileNotFoundError("gs_interfaces message definitions not found in " +
                            ", ".join(str(d) for d in _interface_dirs()))


def msg_class(typename: str):
    return typestore().types[typename]


def serialize(message) -> bytes:
    """CDR bytes of a message built here (its type is the message's own `__msgtype__`)."""
    return bytes(typestore().serialize_cdr(message, message.__msgtype__))


def deserialize(data: bytes | memoryview, typename: str):
    return typestore().deserialize_cdr(data, typename)


# --- builders ---------------------------------------------------------------------------
def stamp_to_ns(timestamp: float) -> int:
    return int(round(timestamp * 1e9))


def time_msg(stamp_ns: int):
    return msg_class("builtin_interfaces/msg/Time")(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)


def header(stamp_ns: int, frame_id: str):
    return msg_class("std_msgs/msg/Header")(stamp=time_msg(stamp_ns), frame_id=frame_id)


def header_ns(msg_header) -> int:
    return int(msg_header.stamp.sec) * 1_000_000_000 + int(msg_header.stamp.nanosec)


def leading_stamp_ns(cdr: bytes | memoryview) -> int:
    """The stamp of a serialised message whose first field is a std_msgs/Header (images,
    camera_info, JointState, ...), read without deserialising the rest."""
    sec, nanosec = np.frombuffer(cdr, dtype="<i4", count=2, offset=4)
    return int(sec) * 1_000_000_000 + int(np.uint32(nanosec))


def color_image(rgb: np.ndarray, stamp_ns: int, frame_id: str):
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    height, width = rgb.shape[:2]
    return msg_class(IMAGE_TYPE)(header=header(stamp_ns, frame_id), height=height, width=width, encoding="rgb8",
                            is_bigendian=0, step=width * 3, data=rgb.reshape(-1))


def depth_image(depth_m: np.ndarray, stamp_ns: int, frame_id: str, encoding: str = "16UC1"):
    """REP-118 depth: 16UC1 millimetres (what a camera driver sends), or 32FC1 metres (a
    render: no millimetre rounding, no 65 m cap); missing and out-of-range readings are 0."""
    if encoding == "16UC1":
        millimetres = np.nan_to_num(depth_m.astype(np.float64) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
        millimetres[(millimetres < 0) | (millimetres > 65535)] = 0.0
        data = np.round(millimetres).astype("<u2")
    elif encoding == "32FC1":
        data = np.nan_to_num(depth_m.astype("<f4"), nan=0.0, posinf=0.0, neginf=0.0)
        data[data < 0] = 0.0
    else:
        raise ValueError(f"depth_image encodes 16UC1 or 32FC1, not {encoding!r}")
    height, width = data.shape
    return msg_class(IMAGE_TYPE)(header=header(stamp_ns, frame_id), height=height, width=width, encoding=encoding,
                            is_bigendian=0, step=width * data.itemsize, data=data.view(np.uint8).reshape(-1))


def camera_info(cam: CameraModel, stamp_ns: int, frame_id: str):
    P = np.zeros((3, 4))
    P[:, :3] = cam.K
    roi = msg_class("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0,
                                                        do_rectify=False)
    return msg_class(CAMERA_INFO_TYPE)(header=header(stamp_ns, frame_id), height=cam.height, width=cam.width,
                                  distortion_model=cam.distortion_model, d=np.array(cam.D, dtype=np.float64),
                                  k=cam.K.reshape(-1).astype(np.float64), r=np.eye(3).reshape(-1),
                                  p=P.reshape(-1), binning_x=0, binning_y=0, roi=roi)


def joint_state(angle: float, stamp_ns: int, joint: str = MOTOR_JOINT, frame_id: str = RIG_FRAME):
    return msg_class(JOINT_STATE_TYPE)(header=header(stamp_ns, frame_id), name=[joint],
                                  position=np.array([angle], dtype=np.float64), velocity=np.zeros(0),
                                  effort=np.zeros(0))


def transform_msg(T: np.ndarray):
    t, q = transform_to_pose(T)
    vector = msg_class("geometry_msgs/msg/Vector3")(x=float(t[0]), y=float(t[1]), z=float(t[2]))
    quat = msg_class("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
    return msg_class("geometry_msgs/msg/Transform")(translation=vector, rotation=quat)


def pose_msg(T: np.ndarray):
    t, q = transform_to_pose(T)
    point = msg_class("geometry_msgs/msg/Point")(x=float(t[0]), y=float(t[1]), z=float(t[2]))
    quat = msg_class("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
    return msg_class(POSE_TYPE)(position=point, orientation=quat)


def pose_stamped(T: np.ndarray, stamp_ns: int, frame_id: str = WORLD_FRAME):
    return msg_class(POSE_STAMPED_TYPE)(header=header(stamp_ns, frame_id), pose=pose_msg(T))


def odometry(T: np.ndarray, stamp_ns: int, frame_id: str, child_frame_id: str,
             covariance: np.ndarray | None = None):
    """nav_msgs/Odometry with the pose only; covariance: the pose's 6x6 (ROS order; None: zeros,
    unknown). No twist estimate: its covariance is left at zero."""
    vector = msg_class("geometry_msgs/msg/Vector3")
    twist = msg_class("geometry_msgs/msg/Twist")(linear=vector(x=0.0, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0,
                                                                                                    z=0.0))
    return msg_class(ODOMETRY_TYPE)(
        header=header(stamp_ns, frame_id), child_frame_id=child_frame_id,
        pose=msg_class("geometry_msgs/msg/PoseWithCovariance")(pose=pose_msg(T),
                                                                 covariance=np.zeros(36) if covariance is None else
                                                                 np.asarray(covariance, dtype=np.float64).reshape(36)),
        twist=msg_class("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=np.zeros(36)))


def transform_stamped(T: np.ndarray, stamp_ns: int, parent: str, child: str):
    return msg_class("geometry_msgs/msg/TransformStamped")(header=header(stamp_ns, parent), child_frame_id=child,
                                                           transform=transform_msg(T))


def tf_message(transforms: list):
    """A TFMessage of TransformStamped messages (transform_stamped)."""
    return msg_class(TF_MESSAGE_TYPE)(transforms=transforms)


def path(poses: list, stamp_ns: int, frame_id: str = WORLD_FRAME):
    """A nav_msgs/Path of PoseStamped messages (pose_stamped)."""
    return msg_class(PATH_TYPE)(header=header(stamp_ns, frame_id), poses=poses)


def rig_static_tf(rig: Rig, stamp_ns: int, head_frame: str = RIG_FRAME, frame_prefix: str = "",
                  driver_links: dict[str, np.ndarray] | None = None):
    """The extrinsics, rig_base (the head) -> cam_<name>, for /tf_static; every frame id of
    the rig's prefixed with frame_prefix. driver_links: the head -> the root of a camera
    driver's own tree (gs_conversions.static_tree), its frame names as the driver gives them."""
    head = frame_prefix + head_frame
    transforms = [transform_stamped(cam.T_base_cam, stamp_ns, head, frame_prefix + camera_frame(cam.name))
                  for cam in rig.cameras]
    transforms += [transform_stamped(T, stamp_ns, head, root) for root, T in (driver_links or {}).items()]
    return tf_message(transforms)


def clock_msg(stamp_ns: int):
    """rosgraph_msgs/Clock: the time of a replay, for nodes with use_sim_time."""
    return msg_class(CLOCK_TYPE)(clock=time_msg(stamp_ns))


def string_msg(text: str):
    return msg_class(STRING_TYPE)(data=text)


def frame_ack(frame_index: int, stamp_ns: int, consumer: str):
    """stamp_ns: the acknowledged frame's own stamp; lockstep players match acks by it."""
    return msg_class(FRAME_ACK_TYPE)(header=header(stamp_ns, RIG_FRAME), frame_index=frame_index, consumer=consumer,
                                     auth_tag=unsigned_tag())


def unsigned_tag() -> np.ndarray:
    """The auth_tag field before gs_conversions.authentication signs the serialized message."""
    return np.zeros(TAG_BYTES, dtype=np.uint8)


def diagnostic_status(name: str, values: dict, level: int = 0, message: str = ""):
    """level: 0 OK, 1 WARN, 2 ERROR (DiagnosticStatus's byte)."""
    key_value = msg_class("diagnostic_msgs/msg/KeyValue")
    return msg_class("diagnostic_msgs/msg/DiagnosticStatus")(
        level=level, name=name, message=message, hardware_id="rigsplat",
        values=[key_value(key=str(k), value=str(v)) for k, v in sorted(values.items())])


def diagnostic_array(statuses: list, stamp_ns: int):
    return msg_class(DIAGNOSTIC_ARRAY_TYPE)(header=header(stamp_ns, ""), status=statuses)


def camera_messages(cam: CameraModel, image: CameraImage, stamp_ns: int, frame_prefix: str = "") -> tuple:
    """(CameraInfo, colour Image, depth Image) of one camera's image, in its optical frame,
    each stamped when it was exposed (the frame's `stamp_ns` where the image has no time)."""
    frame_id = frame_prefix + camera_frame(cam.name)
    color_ns = stamp_ns if image.color_time is None else stamp_to_ns(image.color_time.stamp)
    depth_ns = stamp_ns if image.depth_time is None else stamp_to_ns(image.depth_time.stamp)
    return (camera_info(cam, color_ns, frame_id), color_image(image.rgb, color_ns, frame_id),
            depth_image(image.depth, depth_ns, frame_id))


def rig_frame(frame: RigFrameData, rig: Rig, head_frame: str = RIG_FRAME, frame_prefix: str = ""):
    stamp_ns = stamp_to_ns(frame.timestamp)
    cameras = []
    for cam in rig.cameras:
        image = frame.images[cam.name]
        info, color, depth = camera_messages(cam, image, stamp_ns, frame_prefix)
        color_time, depth_time = image_times(image, frame)
        cameras.append(msg_class(RIG_CAMERA_TYPE)(name=cam.name, color=color, depth=depth, info=info,
                                                  extrinsic=transform_msg(cam.T_base_cam),
                                                  color_motor_angle=float(color_time.motor_angle),
                                                  depth_motor_angle=float(depth_time.motor_angle)))
    has_gt = frame.T_world_rig_gt is not None
    return msg_class(RIG_FRAME_TYPE)(
        header=header(stamp_ns, frame_prefix + head_frame), frame_index=frame.index,
        motor_angle=float(frame.motor_angle),
        cameras=cameras, has_ground_truth=has_gt,
        ground_truth=pose_msg(frame.T_world_rig_gt if has_gt else np.eye(4)),
        station=int(frame.station), has_base_odometry=frame.T_odom_base is not None,
        base_odometry=pose_msg(np.eye(4) if frame.T_odom_base is None else frame.T_odom_base))


# --- a rig as its drivers publish it ----------------------------------------------------------
def rig_description(rig: Rig, stamp_ns: int, topics: RigTopics = RigTopics(), head_frame: str = RIG_FRAME,
                    frame_prefix: str = "", driver_links: dict[str, np.ndarray] | None = None
                    ) -> list[tuple[str, object]]:
    """(topic, message) of what a rig latches: the extrinsics (and driver_links, see
    rig_static_tf) on /tf_static, the calibration text."""
    return [(TF_STATIC_TOPIC, rig_static_tf(rig, stamp_ns, head_frame, frame_prefix, driver_links)),
            (topics.calibration, string_msg(rig.to_yaml()))]


def sensor_topic_types(rig: Rig, topics: RigTopics = RigTopics()) -> dict[str, str]:
    """topic -> type of every topic `sensor_messages` fills, in its order (publishers and bag
    connections are made before the first frame)."""
    types = {topics.motor: JOINT_STATE_TYPE, topics.ground_truth: POSE_STAMPED_TYPE}
    for cam in rig.cameras:
        types.update({topics.info(cam.name): CAMERA_INFO_TYPE, topics.color(cam.name): IMAGE_TYPE,
                      topics.depth(cam.name): IMAGE_TYPE})
    return types


def sensor_messages(frame: RigFrameData, rig: Rig, topics: RigTopics = RigTopics(), frame_prefix: str = "",
                    map_frame: str = WORLD_FRAME) -> list[tuple[str, object]]:
    """(topic, message) of one frame as a real rig's drivers publish it: the motor's
    JointState, the ground truth (when known), and each camera's CameraInfo, colour (rgb8)
    and depth (16UC1) images, all stamped with the frame's time."""
    stamp = stamp_to_ns(frame.timestamp)
    messages = [(topics.motor, joint_state(frame.motor_angle, stamp))]
    if frame.T_world_rig_gt is not None:
        messages.append((topics.ground_truth, pose_stamped(frame.T_world_rig_gt, stamp, frame_prefix + map_frame)))
    for cam in rig.cameras:
        info, color, depth = camera_messages(cam, frame.images[cam.name], stamp, frame_prefix)
        messages += [(topics.info(cam.name), info), (topics.color(cam.name), color), (topics.depth(cam.name), depth)]
    return messages


# --- parsers ----------------------------------------------------------------------------
def _pixels(msg, channels: int, dtype: np.dtype) -> np.ndarray:
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if not (0 < height <= MAX_IMAGE_SIDE and 0 < width <= MAX_IMAGE_SIDE):
        raise MessageError("bad_size", f"image of {width}x{height} pixels (each side 1 to {MAX_IMAGE_SIDE})")
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise MessageError("bad_size", f"step {step} shorter than a row of {row_bytes} bytes")
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size != step * height:
        raise MessageError("bad_size", f"{data.size} data bytes for {height} rows of {step}")
    rows = data.reshape(height, step)[:, :row_bytes]
    big_endian = bool(msg.is_bigendian)
    pixels = rows.copy().view(dtype.newbyteorder(">") if big_endian else dtype)
    return pixels.reshape(height, width, channels) if channels > 1 else pixels.reshape(height, width)


def color_to_numpy(msg) -> np.ndarray:
    """H x W x 3 uint8 RGB from rgb8 / bgr8 / rgba8 / bgra8."""
    if msg.encoding not in COLOR_ENCODINGS:
        raise MessageError("bad_encoding", f"colour encoding {msg.encoding!r} (want one of "
                                           f"{', '.join(COLOR_ENCODINGS)})")
    channels, bgr = COLOR_ENCODINGS[msg.encoding]
    pixels = _pixels(msg, channels, np.dtype(np.uint8))[:, :, :3]
    return np.ascontiguousarray(pixels[:, :, ::-1] if bgr else pixels)


def depth_to_numpy(msg) -> np.ndarray:
    """H x W float32 metres (0 = no reading) from 16UC1 millimetres or 32FC1 metres."""
    if msg.encoding not in DEPTH_ENCODINGS:
        raise MessageError("bad_encoding", f"depth encoding {msg.encoding!r} (want 16UC1 or 32FC1)")
    raw = _pixels(msg, 1, DEPTH_ENCODINGS[msg.encoding])
    if raw.dtype.kind == "u":
        return raw.astype(np.float32) / np.float32(1000.0)
    depth = raw.astype(np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def _rigid(point, quaternion, what: str) -> np.ndarray:
    t = np.array([point.x, point.y, point.z], dtype=np.float64)
    q = np.array([quaternion.x, quaternion.y, quaternion.z, quaternion.w], dtype=np.float64)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))) or np.abs(t).max() > MAX_POSITION_M \
            or abs(np.linalg.norm(q) - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise MessageError("bad_pose", f"{what} with translation {t} and quaternion {q} (a unit quaternion and "
                                       f"a position within {MAX_POSITION_M:g} m)")
    return make_transform(quaternion_to_matrix(q), t)


def transform_from_msg(msg) -> np.ndarray:
    return _rigid(msg.translation, msg.rotation, "transform")


def pose_from_msg(msg) -> np.ndarray:
    return _rigid(msg.position, msg.orientation, "pose")


def camera_model_from_info(info, name: str, T_base_cam: np.ndarray) -> CameraModel:
    K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
    if not (0 < int(info.width) <= MAX_IMAGE_SIDE and 0 < int(info.height) <= MAX_IMAGE_SIDE) \
            or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise MessageError("bad_camera_info", f"camera {name}: size {info.width}x{info.height}, K {K.tolist()}")
    return CameraModel(name, int(info.width), int(info.height), K, T_base_cam, str(info.distortion_model) or
                       "plumb_bob", tuple(float(v) for v in info.d))


def check_image_matches_info(image: np.ndarray, info, what: str) -> None:
    if image.shape[:2] != (int(info.height), int(info.width)):
        raise MessageError("size_mismatch", f"{what} is {image.shape[1]}x{image.shape[0]}, camera_info says "
                                            f"{info.width}x{info.height}")


def rig_frame_from_msg(msg, reference: Rig | None = None) -> tuple[RigFrameData, Rig]:
    """The frame and the rig its cameras describe (motor axis and rate from `reference`)."""
    if not msg.cameras:
        raise MessageError("missing_camera", "rig frame without cameras")
    images, models = {}, []
    stamp_ns = header_ns(msg.header)
    for cam in msg.cameras:
        rgb = color_to_numpy(cam.color)
        depth = depth_to_numpy(cam.depth)
        check_image_matches_info(rgb, cam.info, f"camera {cam.name} colour")
        check_image_matches_info(depth, cam.info, f"camera {cam.name} depth")
        images[cam.name] = CameraImage(rgb, depth, _image_time(cam.color, cam.color_motor_angle, stamp_ns),
                                       _image_time(cam.depth, cam.depth_motor_angle, stamp_ns))
        models.append(camera_model_from_info(cam.info, cam.name, transform_from_msg(cam.extrinsic)))
    if reference is not None:
        missing = set(reference.camera_names) - set(images)
        if missing:
            raise MessageError("missing_camera", f"frame {msg.frame_index} lacks camera(s) {sorted(missing)}")
        # what CameraInfo cannot carry (the lens falloff, the depth registration) is the calibration's
        models = [dataclasses.replace(model, vignetting=reference.camera(model.name).vignetting,
                                      depth_registration_px=reference.camera(model.name).depth_registration_px)
                  if model.name in reference.camera_names else model for model in models]
        rig = Rig(tuple(models), reference.axis_point, reference.axis_direction, reference.rate_rad_per_s,
                  reference.frame_rate_hz, reference.name)
    else:
        rig = Rig(tuple(models))
    angle = float(msg.motor_angle)
    gt = pose_from_msg(msg.ground_truth) if msg.has_ground_truth else None
    frame = RigFrameData(int(msg.frame_index), stamp_ns * 1e-9, angle, images, gt, int(msg.station),
                         pose_from_msg(msg.base_odometry) if msg.has_base_odometry else None)
    return depth_in_color_view(rig, frame), rig


def _image_time(image_msg, motor_angle: float, frame_ns: int) -> ImageTime | None:
    """An image's own time, None where it is the frame's (one trigger)."""
    image_ns = header_ns(image_msg.header)
    if image_ns == frame_ns:
        return None
    if abs(image_ns - frame_ns) > MAX_IMAGE_OFFSET_NS:
        raise MessageError("bad_stamp", f"an image stamped {(image_ns - frame_ns) * 1e-9:+.3f} s from its frame "
                                        f"(at most {MAX_IMAGE_OFFSET_NS * 1e-9:g} s)")
    return ImageTime(image_ns * 1e-9, float(motor_angle))
