"""The SLAM settings (gs_core.config) as ROS parameters of a SLAM node: `slam.<key>`, e.g.
`slam.tracking.method` or, in a --params-file, `slam: {tracking: {method: render}}`.

They show the configuration in effect: the `config` YAML file, then `-p slam.<key>:=VALUE`
overrides, each checked by the setting's own declaration. A few can change while the node
runs (RUNTIME_SETTINGS: what is read afresh each time it is used); a request to set any
other is refused with the reason, since the map, the tracker and their buffers were built
from it.
"""
from __future__ import annotations

import copy

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult

from gs_core.config import (ConfigError, Declaration, SlamConfig, check, checked_value, declaration, declarations,
                            set_setting, setting_value)

from .parameters import ParameterError

PREFIX = "slam."
# Read each time they are used: the end-of-scan refinement's budget (gs_mapper's ~/refine and
# idle refinement) and the loop server's spacing between closures.
RUNTIME_SETTINGS = ("mapping.refine_end_seconds", "mapping.refine_end_iterations", "mapping.refine_end_lr_final",
                    "loop.min_interval")


def with_overrides(config: SlamConfig, overrides: dict) -> SlamConfig:
    """`config` with the node's `slam.*` parameter overrides ({name: rclpy Parameter}) applied,
    each checked as a config file's value; ParameterError names a wrong one."""
    config = copy.deepcopy(config)
    for name, parameter in overrides.items():
        if not name.startswith(PREFIX):
            continue
        key = name[len(PREFIX):]
        try:
            d = declaration(key)
        except KeyError:
            raise ParameterError(f"unknown SLAM setting {name!r}: the settings are listed in docs/settings.md "
                                 f"(e.g. {PREFIX}tracking.method)") from None
        try:
            set_setting(config, key, _checked(d, parameter.value, name))
        except ConfigError as exc:
            raise ParameterError(str(exc)) from None
    try:
        return check(config, "the SLAM settings")
    except ConfigError as exc:
        raise ParameterError(str(exc)) from None


def _checked(d: Declaration, value, name: str):
    if d.kind is list:
        value = list(value)          # rclpy gives arrays as array.array, an empty one as bytes
    return checked_value(d, value, f"parameter {name}")


def descriptor(d: Declaration, read_only: bool) -> ParameterDescriptor:
    extra = ("one of " + ", ".join(d.choices)) if d.choices else ""
    if d.key in RUNTIME_SETTINGS:
        extra = (extra + "; " if extra else "") + "may be set while the node runs"
    out = ParameterDescriptor(description=d.description, read_only=read_only, additional_constraints=extra)
    if d.value_range is not None and d.kind in (int, float):
        low, high = d.value_range
        if d.kind is int:
            out.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=0)]
        else:
            out.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)]
    return out


def ros_value(d: Declaration, value):
    """The setting's value as the ROS parameter holds it (floats as floats, lists as lists)."""
    if d.kind is float:
        return float(value)
    if d.kind is list:
        return [d.item_kind(v) for v in value]
    return value


class SlamSettingsParameters:
    """Declares every setting as `slam.<key>` on a node (declare, once per configure), and
    answers requests to set them: RUNTIME_SETTINGS are checked and applied to the config in
    use, the others refused."""

    def __init__(self, node, lifecycle: bool):
        self.node, self.lifecycle = node, lifecycle
        self.config: SlamConfig | None = None
        self._publishing = False
        node.add_on_set_parameters_callback(self.on_set)

    def publish(self, config: SlamConfig) -> None:
        """Show `config` (the one the node now uses) in the parameters."""
        from rclpy.parameter import Parameter
        self.config = config
        refreshed = []
        self._publishing = True            # rclpy runs the set callbacks on declaring too
        try:
            for d in declarations():
                name, value = PREFIX + d.key, ros_value(d, setting_value(config, d.key))
                if self.node.has_parameter(name):            # a lifecycle node configured again
                    refreshed.append(Parameter(name, value=value))
                    continue
                # Read-only but the few read afresh; a lifecycle node's are refreshed on configure.
                read_only = not (self.lifecycle or d.key in RUNTIME_SETTINGS)
                self.node.declare_parameter(name, value, descriptor(d, read_only), ignore_override=True)
            if refreshed:
                self.node.set_parameters(refreshed)
        finally:
            self._publishing = False

    def on_set(self, parameters) -> SetParametersResult:
        """All or nothing, as a set_parameters request is."""
        changes = []
        for parameter in parameters:
            if not parameter.name.startswith(PREFIX) or self._publishing:
                continue
            key = parameter.name[len(PREFIX):]
            if key not in RUNTIME_SETTINGS:
                return SetParametersResult(successful=False, reason=(
                    f"{parameter.name} is read when the node is configured (from `config` and -p "
                    f"{parameter.name}:=VALUE); settable while it runs: "
                    + ", ".join(PREFIX + k for k in RUNTIME_SETTINGS)))
            try:
                changes.append((key, _checked(declaration(key), parameter.value, parameter.name)))
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        for key, value in changes:
            if self.config is not None:
                set_setting(self.config, key, value)
        return SetParametersResult(successful=True)
