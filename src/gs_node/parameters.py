"""Node parameters: each declared once, as a Param (default, description, accepted values),
resolved against the overrides in the user's words, and listed for `--help` and the README."""
from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter

from gs_conversions.names import MOUNT_FRAME, NODE_PREFIX, ODOM_FRAME, WORLD_FRAME, RigTopics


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

    def descriptor(self, read_only: bool = True) -> ParameterDescriptor:
        # read_only: a plain node reads its parameters once, into self.params, when it starts;
        # a later `set_parameters` would change nothing but what describe_parameters says. A
        # lifecycle node reads them on configure, so they may change while it is unconfigured.
        limits = self.limits()
        descriptor = ParameterDescriptor(description=self.description, read_only=read_only,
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
    "stats_period_s": Param(5.0, "period of the counts in the log (s)", (0.01, None)),
    "diagnostics_period_s": Param(1.0, "period of the node's status on /diagnostics (s; a steady timer)",
                                  (0.01, None)),
    "input_timeout_s": Param(5.0, "an expected input silent this long makes the status WARN, with a warning "
                             "in the log (s; 0: never)", (0.0, None)),
    "counts_out": Param("", "on shutdown, write the counts here (JSON; empty: nowhere)"),
    "max_message_mb": Param(256.0, "raw messages larger than this are dropped unread (MiB)", (0.0, None)),
    "frame_prefix": Param("", "prefix of every TF frame id this node publishes (e.g. 'robot1/'; "
                          "rigsplat launch --namespace NS: 'NS/')"),
    "lifecycle": Param(False, "a managed (rclpy.lifecycle) node: it starts unconfigured, reads its parameters and "
                       "creates its topics on configure and handles inputs only while active (~/change_state; "
                       "rigsplat launch --lifecycle drives it)"),
}
# For the nodes with a ~/pause service (SlamNode.create_pause_service).
PAUSE_PARAMETERS = {"allow_pause": Param(True, "~/pause may stop this node's work (rigsplat launch --live: false)")}
# The TF frames (REP-105), for the nodes that use them.
MAP_FRAME_PARAMETER = {"map_frame": Param(WORLD_FRAME, "TF frame of the map")}
FRAME_PARAMETERS = {
    **MAP_FRAME_PARAMETER,
    "odom_frame": Param(ODOM_FRAME, "TF frame of the odometry (map -> odom carries the loop corrections)"),
    "base_frame": Param(MOUNT_FRAME, "TF frame of the fixed mount (REP-105 base_link); the rotating head is its "
                        "child through the motor joint"),
}
SLAM_PARAMETERS = {
    "config": Param("", "SLAM configuration file (YAML; empty: the defaults); each setting is also the "
                    "parameter slam.<key> (docs/settings.md), and -p slam.<key>:=VALUE overrides the file"),
    "calibration_topic": Param(RigTopics(NODE_PREFIX).calibration, "where rig_driver latches the rig's calibration"),
    "max_held_before_calibration": Param(200, "inputs held until the calibration arrives; more are dropped",
                                         (0, None)),
    "nice": Param(0, "added to this process's scheduling niceness at start (0: none; rigsplat launch "
                  "--background-nice N gives gs_mapper and gs_loop N when free-running, so that the tracker's "
                  "live poses come first)", (0, 19)),
}
# For the nodes that follow the map with SlamNode.keep_replica.
REPLICA_PARAMETERS = {
    "replica_out": Param("", "on shutdown, write the map replica here (PLY; empty: nowhere), for checks"),
}

# Stream QoS (REP-2003): a driver publishes reliable (SystemDefault, keep last 10), a consumer
# subscribes with sensor-data QoS (best effort, keep last 5); a best-effort subscriber matches a
# reliable publisher, not the other way round. rosutil.stream_qos makes the profile.
RELIABILITIES = ("reliable", "best_effort")


def input_qos_parameters(what: str) -> dict[str, Param]:
    return {"input_reliability": Param("best_effort", f"QoS of {what}: best_effort (sensor data, REP-2003) or "
                                       "reliable (lockstep: always reliable)", choices=RELIABILITIES),
            "input_depth": Param(5, f"QoS history depth of {what}", (1, None))}


def output_qos_parameters(what: str) -> dict[str, Param]:
    return {"output_reliability": Param("reliable", f"QoS of {what}: reliable (SystemDefault, REP-2003) or "
                                        "best_effort (lockstep: always reliable)", choices=RELIABILITIES),
            "output_depth": Param(10, f"QoS history depth of {what}", (1, None))}
