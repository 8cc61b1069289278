"""Which topic is which camera: the rig's inputs as its drivers publish (or a bag holds) them.

Two layouts are known without being told:
  rigsplat     <prefix>/<cam>/color/image_raw, <prefix>/<cam>/depth/image_rect_raw,
               <prefix>/<cam>/color/camera_info, <prefix>/motor/joint_states (rigsplat's own bags)
  realsense    realsense2_camera's topics under a per-camera namespace <ns>:
               <ns>/color/image_raw[/compressed], <ns>/aligned_depth_to_color/image_raw[/compressedDepth],
               <ns>/color/camera_info; the camera `up` is the namespace with `up` as one of its
               `_`-separated words (/cam_up, /rig/up/camera, /up_camera)
Anything else is said in a parameters file (rig_driver's parameters, also read by `rigsplat
run/bag convert --topics FILE`):

    rig_driver:
      ros__parameters:
        camera_names: [up, mid, down]
        camera_namespaces: [/cam_up, /cam_mid, /cam_down]   # realsense2_camera namespaces
        color_transport: compressed                         # raw | compressed
        depth_transport: compressedDepth                    # raw | compressedDepth
        motor_topic: /motor_controller/joint_states
        motor_joint: rig_motor
        # or per camera, in camera_names' order: color_topics, depth_topics, info_topics
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from gs_core.yaml_file import read_yaml

from .image_transport import COMPRESSED_DEPTH_SUFFIX, COMPRESSED_SUFFIX, transport_of
from .names import CAMERA_INFO_TYPE, JOINT_STATE_TYPE, MOTOR_JOINT, RigTopics

TRANSPORTS = {"color_transport": ("raw", "compressed"), "depth_transport": ("raw", "compressedDepth")}
LIST_KEYS = ("camera_names", "camera_namespaces", "color_topics", "depth_topics", "info_topics")
TEXT_KEYS = ("motor_topic", "motor_joint", "color_transport", "depth_transport")
REALSENSE_COLOR = "/color/image_raw"
REALSENSE_DEPTH = "/aligned_depth_to_color/image_raw"
REALSENSE_UNALIGNED_DEPTH = "/depth/image_rect_raw"
REALSENSE_INFO = "/color/camera_info"


class TopicMapError(ValueError):
    """A topic map that cannot be made or read; the message says what to give instead."""


@dataclass(frozen=True)
class CameraTopics:
    color: str
    depth: str
    info: str


@dataclass(frozen=True)
class TopicMap:
    cameras: dict[str, CameraTopics]          # camera name -> its topics, in the rig's order
    motor: str = ""                           # JointState topic ("": none)
    motor_joint: str = MOTOR_JOINT
    layout: str = "rigsplat"

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.cameras)

    def image_topics(self) -> dict[str, tuple[str, str, str]]:
        """topic -> (camera, kind, transport)."""
        topics = {}
        for name, cam in self.cameras.items():
            topics[cam.color] = (name, "color", transport_of(cam.color))
            topics[cam.depth] = (name, "depth", transport_of(cam.depth))
        return topics

    @classmethod
    def rigsplat(cls, names, topics: RigTopics = RigTopics(), motor_joint: str = MOTOR_JOINT) -> "TopicMap":
        return cls({n: CameraTopics(topics.color(n), topics.depth(n), topics.info(n)) for n in names},
                   topics.motor, motor_joint, "rigsplat")

    @classmethod
    def realsense(cls, namespaces: dict[str, str], motor: str = "", motor_joint: str = MOTOR_JOINT,
                  color_transport: str = "raw", depth_transport: str = "raw") -> "TopicMap":
        color_suffix = COMPRESSED_SUFFIX if color_transport == "compressed" else ""
        depth_suffix = COMPRESSED_DEPTH_SUFFIX if depth_transport == "compressedDepth" else ""
        cameras = {}
        for name, ns in namespaces.items():
            ns = "/" + ns.strip("/")
            cameras[name] = CameraTopics(ns + REALSENSE_COLOR + color_suffix, ns + REALSENSE_DEPTH + depth_suffix,
                                         ns + REALSENSE_INFO)
        return cls(cameras, motor, motor_joint, "realsense")

    @classmethod
    def from_parameters(cls, params: dict, default: RigTopics = RigTopics(), source: str = "parameters"
                        ) -> "TopicMap":
        """From rig_driver's parameters (camera_names, camera_namespaces, *_topics, *_transport,
        motor_topic, motor_joint); without namespaces or topics, the rigsplat layout under `default`."""
        def fail(problem: str) -> TopicMapError:
            return TopicMapError(f"{source}: {problem}")
        for key in LIST_KEYS:
            value = params.get(key, [])
            if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
                raise fail(f"'{key}' must be a list of strings, got {value!r}")
        for key in TEXT_KEYS:
            if key in params and not isinstance(params[key], str):
                raise fail(f"'{key}' must be a string, got {params[key]!r}")
        for key, allowed in TRANSPORTS.items():
            if params.get(key, "raw") not in allowed:
                raise fail(f"'{key}' must be one of {', '.join(allowed)}, got {params[key]!r}")
        names = list(params.get("camera_names", []))
        if not names:
            raise fail("'camera_names' is empty")
        for key in LIST_KEYS[1:]:
            if params.get(key) and len(params[key]) != len(names):
                raise fail(f"'{key}' has {len(params[key])} entries for {len(names)} camera_names {names}")
        motor_joint = params.get("motor_joint") or MOTOR_JOINT
        namespaces = list(params.get("camera_namespaces", []))
        if namespaces:
            topic_map = cls.realsense(dict(zip(names, namespaces)), params.get("motor_topic") or "", motor_joint,
                                      params.get("color_transport", "raw"), params.get("depth_transport", "raw"))
        else:
            topic_map = cls.rigsplat(names, default, motor_joint)
            topic_map = cls(topic_map.cameras, params.get("motor_topic") or topic_map.motor, motor_joint, "rigsplat")
        cameras = dict(topic_map.cameras)
        for index, name in enumerate(names):
            given = {kind: params[f"{kind}_topics"][index] for kind in ("color", "depth", "info")
                     if params.get(f"{kind}_topics")}
            if given:
                cam = cameras[name]
                cameras[name] = CameraTopics(given.get("color", cam.color), given.get("depth", cam.depth),
                                             given.get("info", cam.info))
        return cls(cameras, topic_map.motor, motor_joint, topic_map.layout)

    @classmethod
    def load(cls, path: str | Path, default: RigTopics = RigTopics()) -> "TopicMap":
        """A parameters file: `rig_driver: {ros__parameters: {...}}` (or `/**:`), or the keys alone."""
        path = Path(path)
        data = read_yaml(path, "a topic map", TopicMapError)
        if isinstance(data, dict):
            for node in ("rig_driver", "/rig_driver", "/**"):
                if isinstance(data.get(node), dict) and isinstance(data[node].get("ros__parameters"), dict):
                    data = data[node]["ros__parameters"]
                    break
        if not isinstance(data, dict):
            raise TopicMapError(f"{path}: not a mapping of rig_driver parameters")
        return cls.from_parameters(data, default, str(path))

    @classmethod
    def discover(cls, topic_types: dict[str, str], names: tuple[str, ...] | None = None,
                 default: RigTopics = RigTopics(), source: str = "bag") -> "TopicMap":
        """The layout of a bag's topics: rigsplat's under `default`, else realsense2_camera's
        (camera names from `names`, else from the namespaces); the motor topic: the layout's,
        else the bag's only JointState topic."""
        infos = sorted(t for t, kind in topic_types.items() if kind == CAMERA_INFO_TYPE)
        prefix = default.prefix.rstrip("/") + "/"
        ours = [t[len(prefix):].split("/")[0] for t in infos if t.startswith(prefix)]
        ours = [n for n in ours if default.info(n) in topic_types and default.color(n) in topic_types]
        if ours and (names is None or set(names) <= set(ours)):
            return cls.rigsplat(names or ours, default)._with_motor(topic_types, default.motor, source)
        namespaces = [t[:-len(REALSENSE_INFO)] for t in infos if t.endswith(REALSENSE_INFO)]
        if not namespaces:
            raise TopicMapError(f"{source}: no camera_info topics of a known layout ({default.info('<cam>')} or "
                                f"<namespace>{REALSENSE_INFO}); give a topic map (--topics FILE)")
        if names is None:
            names = tuple(_camera_name(ns) for ns in namespaces)
            if len(set(names)) != len(names) or not all(n.isidentifier() for n in names):
                raise TopicMapError(f"{source}: cannot name the cameras of namespaces {namespaces}; give "
                                    f"--calibration rig.yaml or a topic map (--topics FILE)")
            by_name = dict(zip(names, namespaces))
        else:
            by_name = {}
            for name in names:
                matches = [ns for ns in namespaces if name in _words(ns)]
                if len(matches) != 1:
                    raise TopicMapError(
                        f"{source}: camera {name!r} matches {len(matches) or 'none'} of the camera namespaces "
                        f"{namespaces}{': ' + str(matches) if matches else ''}; give a topic map (--topics FILE) "
                        f"with camera_namespaces")
                by_name[name] = matches[0]
        cameras = {}
        for name, ns in by_name.items():
            color = _first_present(topic_types, ns + REALSENSE_COLOR, ns + REALSENSE_COLOR + COMPRESSED_SUFFIX)
            depth = _first_present(topic_types, ns + REALSENSE_DEPTH, ns + REALSENSE_DEPTH + COMPRESSED_DEPTH_SUFFIX)
            if color is None:
                raise TopicMapError(f"{source}: camera {name} ({ns}) has no {ns}{REALSENSE_COLOR}[/compressed]")
            if depth is None:
                unaligned = _first_present(topic_types, ns + REALSENSE_UNALIGNED_DEPTH,
                                           ns + REALSENSE_UNALIGNED_DEPTH + COMPRESSED_DEPTH_SUFFIX)
                raise TopicMapError(
                    f"{source}: camera {name} ({ns}) has no {ns}{REALSENSE_DEPTH}[/compressedDepth]" +
                    (f"; {unaligned} is not registered to colour: record with align_depth.enable: true"
                     if unaligned else ""))
            cameras[name] = CameraTopics(color, depth, ns + REALSENSE_INFO)
        return cls(cameras, "", MOTOR_JOINT, "realsense")._with_motor(topic_types, default.motor, source)

    def _with_motor(self, topic_types: dict[str, str], preferred: str, source: str) -> "TopicMap":
        if self.motor and self.motor in topic_types:
            return self
        joints = sorted(t for t, kind in topic_types.items() if kind == JOINT_STATE_TYPE)
        motor = preferred if preferred in joints else joints[0] if len(joints) == 1 else ""
        if not motor and joints:
            raise TopicMapError(f"{source}: {len(joints)} JointState topics {joints}: say which is the motor's "
                                f"(motor_topic in a topic map, --topics FILE)")
        return TopicMap(self.cameras, motor, self.motor_joint, self.layout)

    def with_motor(self, motor: str | None, motor_joint: str | None) -> "TopicMap":
        return TopicMap(self.cameras, motor or self.motor, motor_joint or self.motor_joint, self.layout)


def _words(namespace: str) -> set[str]:
    return {word for segment in namespace.strip("/").split("/") for word in segment.split("_")}


def _camera_name(namespace: str) -> str:
    """/cam_up -> up, /rig/camera_mid -> mid, /down -> down."""
    last = namespace.strip("/").split("/")[-1]
    for prefix in ("cam_", "camera_"):
        if last.startswith(prefix) and len(last) > len(prefix):
            return last[len(prefix):]
    return last


def _first_present(topic_types: dict[str, str], *topics: str) -> str | None:
    return next((t for t in topics if t in topic_types), None)
