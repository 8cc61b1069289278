"""What the nodes share: one boundary that no input crosses as a crash, counted drops with
/diagnostics (every node), and for the SLAM nodes a SLAM config file parameter and the rig
from rig_driver's latched calibration."""
from __future__ import annotations

import json
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from gs_core import rosmsg, rosmsg_map
from gs_core.config import ConfigError, SlamConfig
from gs_core.durable import atomic_write_text
from gs_core.map_sync import MapGap, MapReplica
from gs_core.pipeline import apply_threads
from gs_core.rig import MAX_CALIBRATION_BYTES, CalibrationError, Rig
from rigsplat import slam_topics as topics
from rigsplat.rosutil import LATCHED_QOS, MAP_QOS, RELIABLE_QOS, message_type


# --- parameters ---------------------------------------------------------------------------------
class ParameterError(ValueError):
    """An override the node refuses (unknown name, wrong type, out of range): one line for the user."""


@dataclass(frozen=True)
class Param:
    """A node parameter: its default (which fixes its type), what it means, and the values it
    takes: `range` (low, high) inclusive, None for an open end; or `choices`."""
    default: Any
    description: str
    range: tuple[float | None, float | None] | None = None
    choices: tuple[str, ...] | None = None

    @property
    def type(self) -> Parameter.Type:
        return Parameter.Type.from_parameter_value(self.default)

    def limits(self) -> str:
        """The accepted values, in words ('' when any value of the type is)."""
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.range is None:
            return ""
        low, high = self.range
        if high is None:
            return f">= {low}"
        if low is None:
            return f"<= {high}"
        return f"{low} .. {high}"

    def descriptor(self) -> ParameterDescriptor:
        # read_only: every node reads its parameters once, into self.params, when it starts;
        # a later `set_parameters` would change nothing but what describe_parameters says.
        limits = self.limits()
        descriptor = ParameterDescriptor(description=self.description, read_only=True,
                                         additional_constraints=limits)
        if self.range is not None:
            low, high = self.range
            if self.type == Parameter.Type.INTEGER:
                descriptor.integer_range = [IntegerRange(from_value=-2 ** 63 if low is None else int(low),
                                                         to_value=2 ** 63 - 1 if high is None else int(high),
                                                         step=0)]
            else:
                descriptor.floating_point_range = [FloatingPointRange(
                    from_value=-float("inf") if low is None else float(low),
                    to_value=float("inf") if high is None else float(high), step=0.0)]
        return descriptor

    def resolve(self, name: str, override: Parameter | None) -> Any:
        """The value of the parameter given `override` (None: the default); ParameterError if
        it is refused. An integer for a double is taken (`-p rate:=2`): YAML reads 2 as one."""
        if override is None:
            return self.default
        value, given = override.value, override.type_
        if given == Parameter.Type.INTEGER and self.type == Parameter.Type.DOUBLE:
            value, given = float(value), Parameter.Type.DOUBLE
        if given != self.type:
            raise ParameterError(f"parameter {name!r} must be {_a(type_name(self.type))} (default "
                                 f"{self.default!r}), got {_a(type_name(given))} {value!r}")
        if self.choices is not None and value not in self.choices:
            raise ParameterError(f"parameter {name!r} must be {self.limits()}, got {value!r}")
        if self.range is not None:
            low, high = self.range
            if (low is not None and value < low) or (high is not None and value > high):
                raise ParameterError(f"parameter {name!r} must be {self.limits()}, got {value!r}")
        return value


def type_name(kind: Parameter.Type) -> str:
    """'integer', 'string array', ...: the ROS type in the words of ros2 param."""
    return kind.name.lower().replace("_", " ")


def _a(noun: str) -> str:
    return ("an " if noun[0] in "aeiou" else "a ") + noun


def resolve_parameters(declared: dict[str, Param], overrides: dict[str, Parameter],
                       also_known: set[str] = frozenset()) -> dict[str, Any]:
    """The value of every declared parameter under `overrides`; ParameterError for an override
    the node would otherwise ignore (a typo'd name) or refuse. `also_known`: names rclpy
    declares itself (use_sim_time, ...)."""
    unknown = sorted(set(overrides) - set(declared) - set(also_known))
    if unknown:
        raise ParameterError(f"unknown parameter{'s' if len(unknown) > 1 else ''} "
                             f"{', '.join(repr(n) for n in unknown)}; this node's parameters are: "
                             f"{', '.join(sorted(declared))}")
    return {name: param.resolve(name, overrides.get(name)) for name, param in declared.items()}


def _shown(value: Any) -> str:
    return repr(value) if isinstance(value, str) else json.dumps(value)


def parameter_help(usage: str, declared: dict[str, Param]) -> str:
    """`--help` of a node: how to set parameters, then each with its type, default and meaning."""
    lines = [f"usage: {usage} [--ros-args -p NAME:=VALUE ... --params-file FILE]", "", "parameters:"]
    for name, param in declared.items():
        limits = param.limits()
        lines.append(f"  {name} ({type_name(param.type)}, default {_shown(param.default)}"
                     f"{'; ' + limits if limits else ''})")
        lines.append(f"      {param.description}")
    return "\n".join(lines) + "\n"


def parameter_table(declared: dict[str, Param]) -> str:
    """The README's table of a node's parameters (Markdown)."""
    rows = ["| parameter | type | default | values | meaning |", "|---|---|---|---|---|"]
    for name, param in declared.items():
        cells = (f"`{name}`", type_name(param.type), f"`{_shown(param.default)}`",
                 param.limits(), param.description)
        rows.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    return "\n".join(rows) + "\n"


COUNTING_PARAMETERS = {
    "stats_period_s": Param(5.0, "period of the counts on /diagnostics and in the log (s)", (0.01, None)),
    "counts_out": Param("", "on shutdown, write the counts here (JSON; empty: nowhere)"),
    "max_message_mb": Param(256.0, "raw messages larger than this are dropped unread (MiB)", (0.0, None)),
}
SLAM_PARAMETERS = {
    "config": Param("", "SLAM configuration file (YAML; empty: the defaults)"),
    "calibration_topic": Param("/rig/calibration", "where rig_driver latches the rig's calibration"),
    "max_held_before_calibration": Param(200, "inputs held until the calibration arrives; more are dropped",
                                         (0, None)),
}
# For the nodes that follow the map with SlamNode.keep_replica.
REPLICA_PARAMETERS = {
    "replica_out": Param("", "on shutdown, write the map replica here (PLY; empty: nowhere), for checks"),
}


class CountingNode(Node):
    """Declares `parameters` (plus stats_period_s, counts_out, max_message_mb) into self.params;
    counts dropped inputs by reason and reports the counts in the log and on /diagnostics
    every stats_period_s (and on shutdown to the file counts_out, if set).

    Every subscription, service and timer callback runs inside `guarded`: whatever decoding
    or handling raises is counted by reason and logged (rate-limited), a service answers
    success=False, and the node goes on. One bad message from anyone on the domain must not
    end a node that holds a map. Raw messages above max_message_mb are dropped unread."""

    BASE_PARAMETERS = COUNTING_PARAMETERS

    @classmethod
    def parameters(cls, own: dict[str, Param]) -> dict[str, Param]:
        """Every parameter a node of this class declares, given its own."""
        bare = [name for name, param in own.items() if not isinstance(param, Param)]
        if bare:              # a parameter without a description is a bug of the node, not the user's
            raise TypeError(f"parameters {bare} must be Param(default, description, ...)")
        return {**cls.BASE_PARAMETERS, **own}

    def __init__(self, name: str, parameters: dict[str, Param]):
        super().__init__(name)
        declared = self.parameters(parameters)
        try:
            # rclpy would ignore an override nobody declares and raise a traceback on an
            # integer for a double: both are checked here first, in the user's words.
            values = resolve_parameters(declared, self._parameter_overrides, also_known=set(self._parameters))
        except ParameterError:
            self.destroy_node()
            raise
        for key, param in declared.items():
            self.declare_parameter(key, values[key], param.descriptor(), ignore_override=True)
        self.params = {key: self.get_parameter(key).value for key in declared}
        self.counts: Counter[str] = Counter()
        self._last_logged: dict[str, float] = {}
        self.finished = False
        self.exit_code = 0
        self._diagnostics = self.create_publisher(message_type(rosmsg.DIAGNOSTIC_ARRAY), "/diagnostics",
                                                  RELIABLE_QOS)
        self.create_timer(float(self.params["stats_period_s"]), self.log_counts)

    # --- the boundary -------------------------------------------------------------------------
    def guarded(self, callback, where: str):
        """callback, with every exception it raises counted as a drop instead of ending the node."""
        def call(*args):
            try:
                return callback(*args)
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as exc:          # noqa: BLE001 - this is the boundary
                self.drop(f"error_{type(exc).__name__}", f"{where}: {exc!r}"[:500])
                return None
        return call

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
        handle = self.guarded(callback, f"message on {topic}")
        if kwargs.get("raw"):
            limit = int(float(self.params["max_message_mb"]) * 2 ** 20) if hasattr(self, "params") else None

            def bounded(data: bytes):
                if limit is not None and len(data) > limit:
                    self.drop("oversized", f"{topic}: {len(data)} bytes (max_message_mb "
                                           f"{self.params['max_message_mb']})")
                    return None
                return handle(data)
            return super().create_subscription(msg_type, topic, bounded, qos_profile, **kwargs)
        return super().create_subscription(msg_type, topic, handle, qos_profile, **kwargs)

    def create_service(self, srv_type, srv_name, callback, **kwargs):
        def answer(request, response):
            try:
                return callback(request, response)
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as exc:          # noqa: BLE001 - this is the boundary
                self.drop(f"error_{type(exc).__name__}", f"service {srv_name}: {exc!r}"[:500])
                for field, value in (("success", False), ("message", f"failed: {exc!r}"[:500])):
                    if hasattr(response, field):
                        setattr(response, field, value)
                return response
        return super().create_service(srv_type, srv_name, answer, **kwargs)

    def create_timer(self, timer_period_sec, callback, *args, **kwargs):
        return super().create_timer(timer_period_sec, self.guarded(callback, "timer"), *args, **kwargs)

    # --- counts ---------------------------------------------------------------------------------
    def close(self) -> None:
        """On shutdown: the counts to `counts_out` (JSON), for supervisors and tests; the map
        replica (if this node keeps one) to `replica_out`."""
        if self.params["counts_out"]:
            atomic_write_text(self.params["counts_out"], json.dumps(dict(self.counts), indent=1, sort_keys=True))
        if self.params.get("replica_out") and getattr(self, "replica", None) is not None:
            self.replica.map.save_ply(self.params["replica_out"])

    def drop(self, reason: str, detail: str) -> None:
        """Count a refused input; log the first of each reason, then at most once per stats period."""
        key = "dropped_" + reason
        self.counts[key] += 1
        now = time.monotonic()
        if now - self._last_logged.get(key, -float("inf")) >= float(self.params["stats_period_s"]):
            self._last_logged[key] = now
            self.get_logger().warning(f"dropped input ({reason}, {self.counts[key]} so far): {detail}")

    def log_counts(self) -> None:
        if not self.counts:
            return
        self.get_logger().info("counts: " + ", ".join(f"{k}={v}" for k, v in sorted(self.counts.items())))
        dropped = sum(v for k, v in self.counts.items() if k.startswith("dropped_"))
        status = rosmsg.diagnostic_status(self.get_fully_qualified_name(), dict(self.counts), warn=dropped > 0,
                                          message=f"{dropped} inputs dropped")
        self._diagnostics.publish(rosmsg.serialize(rosmsg.diagnostic_array([status], time.time_ns()),
                                                   rosmsg.DIAGNOSTIC_ARRAY))


class SlamNode(CountingNode):
    """Adds `config` (a SLAM YAML file) and the rig from `calibration_topic`.

    Inputs that need the rig are subscribed with `subscribe_with_rig`: what arrives before the
    calibration is held (up to `max_held_before_calibration`) and handled once it is there.
    The calibration is latched, but DDS discovery runs per pair of nodes: under load a node
    can match the tracker (and get its first tracked frame) seconds before it matches
    rig_driver, and a lockstep replay would wait for ever on a frame dropped for that."""

    BASE_PARAMETERS = {**CountingNode.BASE_PARAMETERS, **SLAM_PARAMETERS}

    def __init__(self, name: str, parameters: dict[str, Param]):
        super().__init__(name, parameters)
        try:
            self.config = SlamConfig.load(self.params["config"]) if self.params["config"] else SlamConfig()
        except ConfigError as exc:
            raise SystemExit(str(exc)) from exc
        # The tracker and the mapper compute at once; gs_loop mostly waits for them.
        self.torch_threads = apply_threads(self.config, sharing=2)
        self.rig: Rig | None = None
        self._held: deque = deque()
        self.create_subscription(message_type(rosmsg.STRING), self.params["calibration_topic"],
                                 self._on_calibration, LATCHED_QOS, raw=True)

    def _on_calibration(self, data: bytes) -> None:
        """The first valid calibration is latched: a rig cannot change under a map, and a
        different one later (from anyone on the domain) is refused and counted."""
        if len(data) > MAX_CALIBRATION_BYTES:
            self.drop("bad_calibration", f"{len(data)} bytes (at most {MAX_CALIBRATION_BYTES})")
            return
        try:
            rig = Rig.from_yaml(rosmsg.deserialize(data, rosmsg.STRING).data, "calibration topic")
        except (CalibrationError, ValueError) as exc:
            self.drop("bad_calibration", str(exc))
            return
        if self.rig is not None:
            if rig.to_yaml() != self.rig.to_yaml():
                self.drop("calibration_changed", "a calibration other than the latched one; kept the first")
            return
        self.rig = rig
        self.on_rig(self.rig)
        if self._held:
            self.get_logger().info(f"calibration arrived: handling {len(self._held)} inputs held for it")
        while self._held:
            callback, data = self._held.popleft()
            callback(data)

    def on_rig(self, rig: Rig) -> None:
        """Called once the rig's calibration arrives (override to build what needs it)."""

    def subscribe_with_rig(self, msg_type: str, topic: str, callback, qos, hold: bool = True) -> None:
        """A raw subscription whose callback runs only once the rig is known (see the class);
        hold=False drops what comes before (live sensor data is stale by then)."""
        def hold_or_handle(data: bytes) -> None:
            if self.rig is not None:
                callback(data)
            elif hold and len(self._held) < int(self.params["max_held_before_calibration"]):
                self._held.append((callback, data))
                self.counts["held_for_calibration"] += 1
            else:
                self.drop("no_calibration", f"{topic}: no rig calibration yet"
                          + (f" and {len(self._held)} inputs already held" if hold else ""))
        self.create_subscription(message_type(msg_type), topic, hold_or_handle, qos, raw=True)

    def parse_tracked_frame(self, data: bytes, handled: dict):
        """(message, RigFrameData, T_world_rig) of a TrackedFrame, or None (counted) if unusable
        or not newer than every frame in `handled` (by index: a resend, or out of order)."""
        try:
            msg = rosmsg.deserialize(data, rosmsg_map.TRACKED_FRAME)
            frame, _ = rosmsg.rig_frame_from_msg(msg.frame, self.rig)
            T = rosmsg.pose_from_msg(msg.pose)
            if handled and frame.index <= max(handled):
                self.drop("out_of_order", f"frame {frame.index} after frame {max(handled)}")
                return None
            return msg, frame, T
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, str(exc))
        except Exception as exc:          # a message rosbags cannot decode at all
            self.drop("undecodable", str(exc))
        return None

    def keep_replica(self, device, on_update=None) -> MapReplica:
        """Follow the mapper's /map/updates into a replica; a missed update asks for a resync.
        on_update(message) runs after each applied update. Parameter replica_out: on
        shutdown, the replica is written there (PLY), for checks: declared by the node, from
        REPLICA_PARAMETERS, so that it is known when the overrides are checked."""
        self.replica = MapReplica(device)
        self._resync_requested = False
        self._resync = self.create_publisher(message_type(rosmsg.STRING), topics.MAP_RESYNC, RELIABLE_QOS)
        self._on_replica_update = on_update
        self.create_subscription(message_type(rosmsg_map.MAP_UPDATE), topics.MAP_UPDATES, self._on_map_update,
                                 MAP_QOS, raw=True)
        return self.replica

    def request_resync(self, why: str) -> None:
        """Ask the mapper for a full snapshot of the map."""
        self.get_logger().warning(f"{why}; asking the mapper for a resync")
        self._resync.publish(rosmsg.serialize(rosmsg.string_msg(self.get_name()), rosmsg.STRING))
        self._resync_requested = True
        self.counts["resyncs_requested"] += 1

    def _on_map_update(self, data: bytes) -> None:
        try:
            msg = rosmsg.deserialize(data, rosmsg_map.MAP_UPDATE)
            self.replica.apply(rosmsg_map.map_delta_from_msg(msg))
        except MapGap as exc:
            self.counts["map_gaps"] += 1
            if not self._resync_requested:
                self.request_resync(f"map replica out of step ({exc})")
            return
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, f"map update: {exc}")
            return
        except ValueError as exc:          # versions or sizes a replica must not take
            self.drop("bad_map_update", str(exc))
            return
        if msg.full:
            self._resync_requested = False
            self.counts["map_snapshots"] += 1
        self.counts["map_updates"] += 1
        if self._on_replica_update is not None:
            self._on_replica_update(msg)
