"""What the nodes share: one boundary that no input crosses as a crash, counted drops, health
on /diagnostics every second (every node: levels, input rates, silent inputs), the lifecycle
(`lifecycle:=true`: a managed node) and ~/pause, and for the SLAM nodes a SLAM config file
parameter and the rig from rig_driver's latched calibration."""
from __future__ import annotations

import contextlib

import json
import os
import threading
import time
from collections import Counter, deque

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.client import Client
from rclpy.exceptions import InvalidHandle
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNodeMixin, TransitionCallbackReturn
from rclpy.lifecycle.publisher import LifecyclePublisher
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.service import Service
from rclpy.subscription import Subscription
from rclpy.time_source import TimeSource
from rclpy.timer import Timer

from gs_conversions import names, rosmsg, rosmsg_map
from gs_conversions.authentication import KEY_ENV, SIGNED_TYPES, Authenticator, AuthKeyError
from gs_core.config import ConfigError, SlamConfig
from gs_core.durable import atomic_write_text
from gs_core.loop import LoopClosureResult
from gs_core.loop.plausibility import CorrectionLimits, implausible_correction
from gs_core.map_sync import MapGap, MapReplica
from gs_core.rig import MAX_CALIBRATION_BYTES, CalibrationError, Rig
from gs_core.threads import CoreShare, apply_threads
from gs_node import slam_settings
from gs_node.health import HealthMonitor
from gs_node.parameters import COUNTING_PARAMETERS, SLAM_PARAMETERS, Param, ParameterError, resolve_parameters
from gs_node.rosutil import LATCHED_QOS, MAP_QOS, RELIABLE_QOS, class_typename, message_type

SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


class _Handoff:
    """A service call that waits for the work: run once, by the first thread to take it (the
    caller's, once work_lock is free, or the work's, between two of its steps)."""

    def __init__(self, run):
        self.run = run
        self.claimed = threading.Lock()
        self.done = threading.Event()
        self.result = None

    def take(self) -> None:
        if self.claimed.acquire(blocking=False):
            try:
                self.result = self.run()
            finally:
                self.done.set()


class CountingNode(LifecycleNodeMixin, Node):
    """Declares `parameters` (plus stats_period_s, counts_out, max_message_mb, ...) into
    self.params; counts dropped inputs by reason and logs the counts every stats_period_s (and
    on shutdown writes them to the file counts_out, if set).

    Every diagnostics_period_s (a steady timer: it runs while no /clock does) /diagnostics
    gets the node's status (gs_node.health: OK, WARN for an expected input silent for
    input_timeout_s or drops in the last window, or while paused or inactive, ERROR for a
    failed callback in it), its counts and the input rates, stamped with the node's clock. A
    subscription made with expected=True is an input whose silence is warned of (and logged,
    rate-limited).

    Every subscription, service and timer callback runs inside `guarded`: whatever decoding
    or handling raises is counted by reason and logged (rate-limited), a service answers
    success=False, and the node goes on. One bad message from anyone on the domain must not
    end a node that holds a map. Raw messages above max_message_mb are dropped unread.

    A node builds what it needs in `configure_node` (publishers, subscriptions, timers,
    services, from self.params), starts in `activate_node`, stops in `deactivate_node` and
    lets go of what it holds in `cleanup_node`. A plain node (the default) runs configure and
    activate as it is constructed. With `lifecycle:=true` it is a managed node: it answers
    ~/change_state and ~/get_state (lifecycle_msgs), starts unconfigured, and its parameters
    may be set until it is configured, which reads them. Configured, its publishers are
    lifecycle publishers (silent unless active); what its subscriptions and timers get while
    inactive is ignored (counted as ignored_inactive), except what is made with
    any_state=True (the latched calibration: configuration, sent once). Its services are
    answered in every configured state, and /diagnostics says it is inactive. Cleanup
    writes what shutdown writes (close()) and destroys every entity configure made; shutdown
    ends the process. A transition that fails (a missing config file, a folder that cannot
    be written) is logged and answered success=false, and the node stays where it was."""

    BASE_PARAMETERS = COUNTING_PARAMETERS
    PARAMETER_NAMESPACES: tuple[str, ...] = ()       # names under these a subclass declares itself
    EXECUTOR_THREADS = 1                              # 2: the work beside parameters and diagnostics

    @classmethod
    def parameters(cls, own: dict[str, Param]) -> dict[str, Param]:
        """Every parameter a node of this class declares, given its own."""
        bare = [name for name, param in own.items() if not isinstance(param, Param)]
        if bare:              # a parameter without a description is a bug of the node, not the user's
            raise TypeError(f"parameters {bare} must be Param(default, description, ...)")
        return {**cls.BASE_PARAMETERS, **own}

    def __init__(self, name: str, parameters: dict[str, Param]):
        Node.__init__(self, name)
        # The node's work (its subscriptions, services and timers, made after this) runs one
        # callback at a time in this group. rclpy's parameter services, made above, and the
        # diagnostics stay in the default group: a node with EXECUTOR_THREADS 2 (rosutil.run_node)
        # answers them while a frame is mapped or the map refined.
        self.work_group = MutuallyExclusiveCallbackGroup()
        # Held by every work callback, and by run_node while it writes the outputs: a callback
        # still running when the node is asked to stop finishes first, none starts after.
        self.work_lock = threading.Lock()
        self.closing = False
        self._receivers: dict = {}          # subscription -> its handler without the lock (take_waiting)
        # Services answered between the steps of long work (create_service(between_steps=True)):
        # they wait in a group of their own, not behind the work.
        self.between_steps_group = MutuallyExclusiveCallbackGroup()
        self._handoffs: list[_Handoff] = []
        self._handoff_lock = threading.Lock()
        self._declared = declared = self.parameters(parameters)
        try:
            # rclpy would ignore an override nobody declares and raise a traceback on an
            # integer for a double: both are checked here first, in the user's words. What
            # rclpy declares itself (use_sim_time, by its TimeSource) is known too.
            values = resolve_parameters(declared, self._parameter_overrides, also_known=set(self._parameters) | {
                name for name in self._parameter_overrides if name.startswith(self.PARAMETER_NAMESPACES)})
        except ParameterError:
            self.destroy_node()
            raise
        self.lifecycle = bool(values["lifecycle"])
        for key, param in declared.items():
            read_only = not self.lifecycle or key == "lifecycle"
            self.declare_parameter(key, values[key], param.descriptor(read_only), ignore_override=True)
        self.params = self._read_parameters()
        try:
            self.auth = Authenticator.from_environment()
        except AuthKeyError as exc:
            self.destroy_node()
            raise SystemExit(str(exc)) from exc
        self.get_logger().info("the suite's messages are signed and checked (RIGSPLAT_AUTH_KEY)" if self.auth.enabled
                               else f"no {KEY_ENV}: messages from anyone on the domain are taken")
        self.counts: Counter[str] = Counter()
        self._last_logged: dict[str, float] = {}
        self.finished = False
        self.exit_code = 0
        self.configured = self.active = self.paused = False
        self._entities: list | None = None          # what configure made (cleanup destroys it)
        self.health = self._new_health()
        if not self.lifecycle:
            self._configure()
            self._activate()
            return
        # Transitions build and destroy what the work uses: they wait for the work's callback.
        LifecycleNodeMixin.__init__(self, callback_group=self.work_group)
        # Reading the state machine touches nothing the work uses: those services answer beside
        # it (a get_state waited out a whole ~/refine), in the default group.
        for service in (self._service_get_state, self._service_get_available_states,
                        self._service_get_available_transitions, self._service_get_transition_graph):
            service.callback_group = self.default_callback_group
            self.default_callback_group.add_entity(service)
        self.add_on_set_parameters_callback(self._parameter_change)
        self.get_logger().info("lifecycle node, unconfigured: configure and activate it through ~/change_state")

    def _read_parameters(self) -> dict:
        return {key: self.get_parameter(key).value for key in self._declared}

    def _new_health(self) -> HealthMonitor:
        return HealthMonitor(time.monotonic(), float(self.params["input_timeout_s"]),
                             window_s=max(5.0, float(self.params["diagnostics_period_s"])))

    # --- the node's life: configure, activate, deactivate, cleanup ------------------------------
    def configure_node(self) -> None:
        """Create the node's publishers, subscriptions, timers and services from self.params
        (override, calling super() first)."""

    def activate_node(self) -> None:
        """Start what runs on its own (override: rig_driver's replay)."""

    def deactivate_node(self) -> None:
        """Stop what activate_node started (override)."""

    def cleanup_node(self) -> None:
        """Let go of what configure_node built beyond its entities (override: maps, trackers)."""

    def _configure(self) -> None:
        self._entities = []
        self.paused = False
        self.health = self._new_health()
        self._diagnostics = self.create_publisher(message_type(names.DIAGNOSTIC_ARRAY_TYPE), names.DIAGNOSTICS_TOPIC,
                                                  RELIABLE_QOS, managed=False)
        self.create_timer(float(self.params["stats_period_s"]), self.log_counts,
                          callback_group=self.default_callback_group)
        self.create_timer(float(self.params["diagnostics_period_s"]), self.publish_diagnostics, any_state=True,
                          callback_group=self.default_callback_group)
        self.configure_node()
        self.configured = True

    def _activate(self) -> None:
        self.active = True
        self.health.restart(time.monotonic())
        self.activate_node()

    def _deactivate(self) -> None:
        self.active = False
        self.deactivate_node()

    def _release(self) -> None:
        """Everything configure made, destroyed; the node is as constructed."""
        self.active = self.configured = False
        self.cleanup_node()
        for entity in reversed(self._entities or []):
            if isinstance(entity, LifecyclePublisher):
                self.destroy_lifecycle_publisher(entity)
            elif isinstance(entity, Publisher):
                self.destroy_publisher(entity)
            elif isinstance(entity, Subscription):
                self.destroy_subscription(entity)
            elif isinstance(entity, Timer):
                self.destroy_timer(entity)
            elif isinstance(entity, Service):
                self.destroy_service(entity)
            elif isinstance(entity, Client):
                self.destroy_client(entity)
        self._entities = None

    def _transition(self, name: str, step, state, base) -> TransitionCallbackReturn:
        """Run a transition's step, then rclpy's own (the lifecycle publishers); a step that
        raises is logged and fails the transition (rclpy would turn it into a bare ERROR)."""
        try:
            step()
        except (Exception, SystemExit) as exc:      # SystemExit: what a plain node ends with at start
            self.get_logger().error(f"lifecycle: {name} failed: {exc}")
            return FAILURE
        result = base(state)
        if result == SUCCESS:
            self.get_logger().info(f"lifecycle: {name} done")
        return result

    def on_configure(self, state) -> TransitionCallbackReturn:
        def configure():
            self.params = self._read_parameters()
            try:
                self._configure()
            except BaseException:
                self._release()
                raise
        return self._transition("configure", configure, state, super().on_configure)

    def on_activate(self, state) -> TransitionCallbackReturn:
        result = super().on_activate(state)          # enables the lifecycle publishers
        if result != SUCCESS:
            return result
        result = self._transition("activate", self._activate, state, lambda _: SUCCESS)
        if result != SUCCESS:
            self.active = False
            super().on_deactivate(state)
        return result

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        return self._transition("deactivate", self._deactivate, state, super().on_deactivate)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        def cleanup():
            self.close()
            self._release()
        return self._transition("cleanup", cleanup, state, super().on_cleanup)

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        def shutdown():
            if self.active:
                self._deactivate()
            self.finished = True          # run_node stops spinning, closes the node and destroys it
        return self._transition("shutdown", shutdown, state, super().on_shutdown)

    def on_error(self, state) -> TransitionCallbackReturn:
        self._release()
        return SUCCESS          # back to unconfigured

    def _parameter_change(self, parameters) -> SetParametersResult:
        """A lifecycle node reads its parameters on configure: they may change until then."""
        for parameter in parameters:
            param = self._declared.get(parameter.name)
            if param is None:
                continue
            if self.configured:
                return SetParametersResult(successful=False, reason=f"{parameter.name}: read on configure; "
                                           "clean the node up (lifecycle cleanup) to change it")
            try:
                param.resolve(parameter.name, parameter)
            except ParameterError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _own(self, entity):
        if getattr(self, "_entities", None) is not None:
            self._entities.append(entity)
        return entity

    # --- pause ------------------------------------------------------------------------------------
    def create_pause_service(self, what: str) -> None:
        """~/pause (std_srvs/SetBool): data true pauses, false resumes; `what` is what pausing does."""
        self._pause_means = what
        self.create_service(message_type(names.SET_BOOL_TYPE), "~/pause", self._on_pause)

    def _on_pause(self, request, response):
        if not self.params["allow_pause"]:
            self.counts["service_refused"] += 1
            response.success, response.message = False, "refused: pause is switched off (parameter allow_pause)"
            return response
        self.paused = bool(request.data)
        response.success = True
        response.message = f"paused: {self._pause_means}" if self.paused else "resumed"
        self.get_logger().info(f"~/pause: {response.message}")
        return response

    # --- names and time ---------------------------------------------------------------------------
    def frame_id(self, name: str) -> str:
        """A TF frame id as this node publishes it: with its frame_prefix."""
        return self.params["frame_prefix"] + name

    def now_ns(self) -> int:
        """The node's clock (ROS time: /clock under use_sim_time), for stamps of what is not data."""
        return self.get_clock().now().nanoseconds

    # --- the boundary -------------------------------------------------------------------------
    def guarded(self, callback, where: str, work: bool = True):
        """callback, with every exception it raises counted as a drop instead of ending the node;
        work: it runs in the work window (not the diagnostics, which run beside the work)."""
        def call(*args):
            try:
                with self.work_window() if work else contextlib.nullcontext():
                    return callback(*args)
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as exc:          # noqa: BLE001 - this is the boundary
                self.record_failure()
                self.drop(f"error_{type(exc).__name__}", f"{where}: {exc!r}"[:500])
                return None
        return call

    def work_window(self):
        """What a callback's work runs inside (SlamNode: its CoreShare window)."""
        return contextlib.nullcontext()

    def _as_work(self, callback, group):
        """callback under work_lock when it is in the work group (and skipped once closing)."""
        if group is None or group is not getattr(self, "work_group", None):
            return callback

        def work(*args):
            with self.work_lock:
                if self.closing:
                    self.counts["ignored_closing"] += 1
                    return args[-1] if len(args) == 2 else None        # a service: its response
                return callback(*args)
        return work

    def create_subscription(self, msg_type, topic, callback, qos_profile, expected: bool = False,
                            any_state: bool = False, **kwargs):
        """expected: an input whose silence for input_timeout_s is a warning (see the class).
        Health knows the topic by its resolved name (the namespace's, remapped). any_state: a
        lifecycle node takes it while inactive too."""
        if isinstance(getattr(callback, "__self__", None), TimeSource):      # /clock, rclpy's own
            return super().create_subscription(msg_type, topic, callback, qos_profile, **kwargs)
        kwargs.setdefault("callback_group", self.work_group)
        guarded = self.guarded(callback, f"message on {topic}")
        resolved = [topic]

        def handle(*args):
            if not (self.active or any_state):
                self.counts["ignored_inactive"] += 1
                return None
            self.health.arrived(resolved[0], time.monotonic())
            return guarded(*args)
        if kwargs.get("raw"):
            limit = int(float(self.params["max_message_mb"]) * 2 ** 20)
            signed = class_typename(msg_type) if self.auth.enabled else None
            signed = signed if signed in SIGNED_TYPES else None

            def bounded(data: bytes):
                if len(data) > limit:
                    self.drop("oversized", f"{topic}: {len(data)} bytes (max_message_mb "
                                           f"{self.params['max_message_mb']})")
                    return None
                if signed is not None and not self.auth.verify(signed, data):
                    self.drop("unauthenticated", f"{topic}: a message not signed under this run's key "
                                                 f"({KEY_ENV}); is its publisher one of the suite's?")
                    return None
                return handle(data)
            receive = bounded
        else:
            receive = handle
        subscription = super().create_subscription(msg_type, topic, self._as_work(receive, kwargs["callback_group"]),
                                                   qos_profile, **kwargs)
        self._receivers[subscription] = receive
        resolved[0] = subscription.topic_name
        if expected:
            self.health.expect(resolved[0])
        return self._own(subscription)

    def take_waiting(self, subscription) -> int:
        """Handle every message already waiting in the subscription's reader, now, from inside
        a work callback (the executor would take them one per turn, and a work timer due again
        takes the turn first: a mapper busy mapping took in a few frames per frame mapped, and
        the rest waited unseen in DDS). Returns how many it took."""
        receive, taken = self._receivers[subscription], 0
        while True:
            try:
                with subscription.handle:
                    got = subscription.handle.take_message(subscription.msg_type, subscription.raw)
            except InvalidHandle:          # destroyed meanwhile (the node is closing)
                return taken
            if got is None:
                return taken
            receive(got[0])
            taken += 1

    def destroy_input(self, subscription) -> None:
        """Unsubscribe (made by create_subscription): its health expectation goes with it."""
        self.health.forget(subscription.topic_name)
        if self._entities is not None and subscription in self._entities:
            self._entities.remove(subscription)
        self.destroy_subscription(subscription)

    def create_publisher(self, *args, managed: bool = True, **kwargs):
        """A lifecycle node's publishers are lifecycle publishers (silent unless active), but
        managed=False. rclpy's own (parameter events) are made before the lifecycle is known."""
        if getattr(self, "lifecycle", False) and managed:
            publisher = self.create_lifecycle_publisher(*args, **kwargs)
            if self.active:          # made after activation (rig_driver's camera topics): enabled now
                publisher.on_activate(None)
        else:
            publisher = super().create_publisher(*args, **kwargs)
        auth = getattr(self, "auth", None)          # rclpy's own publishers come before it
        typename = class_typename(args[0] if args else kwargs["msg_type"])
        if auth is not None and auth.enabled and typename in SIGNED_TYPES:
            publish = publisher.publish

            def publish_signed(data: bytes) -> None:        # the nodes publish CDR bytes
                publish(auth.sign(typename, data))
            publisher.publish = publish_signed
        return self._own(publisher)

    def create_service(self, srv_type, srv_name, callback, between_steps: bool = False, **kwargs):
        """between_steps: a service that reads what the work changes but must not wait for a
        long run of it (a save or a render during a 60 s ~/refine): it runs under work_lock
        as the work does, at once when no work runs, else at the work's next
        serve_between_steps() (long work calls it between two steps), else once it is done."""
        # rclpy's parameter services come before the work group: they keep the default one.
        kwargs.setdefault("callback_group", self.between_steps_group if between_steps
                          else getattr(self, "work_group", None))

        def answer(request, response):
            try:
                return callback(request, response)
            except (KeyboardInterrupt, SystemExit):
                raise
            except Exception as exc:          # noqa: BLE001 - this is the boundary
                self.record_failure()
                self.drop(f"error_{type(exc).__name__}", f"service {srv_name}: {exc!r}"[:500])
                for field, value in (("success", False), ("message", f"failed: {exc!r}"[:500])):
                    if hasattr(response, field):
                        setattr(response, field, value)
                return response
        callback_group = kwargs.pop("callback_group")
        wrapped = self._handed_to_work(answer) if between_steps else self._as_work(answer, callback_group)
        return self._own(super().create_service(srv_type, srv_name, wrapped, callback_group=callback_group,
                                                **kwargs))

    def _handed_to_work(self, callback):
        """callback(request, response) under work_lock, run by this thread once the lock is
        free or by the work holding it at its next serve_between_steps(), whichever is first."""
        def call(request, response):
            def run():
                if self.closing:
                    self.counts["ignored_closing"] += 1
                    return response
                return callback(request, response)
            job = _Handoff(run)
            with self._handoff_lock:
                self._handoffs.append(job)
            try:
                while not job.done.is_set():
                    if self.work_lock.acquire(timeout=0.05):
                        try:
                            job.take()
                        finally:
                            self.work_lock.release()
            finally:
                with self._handoff_lock:
                    if job in self._handoffs:
                        self._handoffs.remove(job)
            return job.result
        return call

    def serve_between_steps(self) -> None:
        """Run the service calls waiting for the work (create_service(between_steps=True)).
        Long work that holds work_lock calls it between two of its steps, where what it
        changes is whole (the map between two optimiser steps)."""
        with self._handoff_lock:
            jobs, self._handoffs = self._handoffs, []
        for job in jobs:
            job.take()

    def create_timer(self, timer_period_sec, callback, *args, any_state: bool = False, **kwargs):
        """any_state: it runs while a lifecycle node is inactive too. On the steady clock unless
        told otherwise: under use_sim_time a ROS-time timer stops with /clock, and a replay's
        /clock stops when the bag ends, with frames still waiting to be mapped."""
        kwargs.setdefault("callback_group", self.work_group)
        kwargs.setdefault("clock", Clock(clock_type=ClockType.STEADY_TIME))
        work = kwargs["callback_group"] is self.work_group
        guarded = self.guarded(callback, "timer", work=work)
        made = []

        def tick():
            if self.active or any_state:
                guarded()
            if work and made:
                # A work timer's period counts from the end of its run (fixed delay, not
                # fixed rate). rclpy's executor offers ready timers before subscriptions,
                # and with two threads a subscription whose group is busy is passed over:
                # a work timer that is due again as soon as it ends (the mapper's 20 ms
                # poll, a 0.25 s idle refinement every 0.1 s) then starved the mapper's
                # frame subscription for minutes (measured: 1 of 125 frames mapped while
                # the bag played). Reset here, the timer is not due for a period, and a
                # waiting message is taken first.
                made[0].reset()
        made.append(super().create_timer(timer_period_sec, self._as_work(tick, kwargs["callback_group"]), *args,
                                         **kwargs))
        return self._own(made[0])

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
        self.health.dropped(time.monotonic())
        self.log_limited(key, float(self.params["stats_period_s"]),
                         f"dropped input ({reason}, {self.counts[key]} so far): {detail}")

    def record_failure(self) -> None:
        """A callback (or the work it started) failed: ERROR on /diagnostics for a while."""
        self.health.failed(time.monotonic())

    def log_limited(self, key: str, period_s: float, text: str, info: bool = False) -> None:
        """A warning (info: an info line), at most once per period_s for each key."""
        now = time.monotonic()
        if now - self._last_logged.get(key, -float("inf")) >= period_s:
            self._last_logged[key] = now
            if info:          # one call site per severity: rclpy refuses a site that changes it
                self.get_logger().info(text)
            else:
                self.get_logger().warning(text)

    def log_counts(self) -> None:
        if not self.counts:
            return
        self.get_logger().info("counts: " + ", ".join(f"{k}={v}" for k, v in sorted(self.counts.items())))

    def health_problems(self, now: float) -> list[str]:
        """What else makes this node's status WARN (override, adding to super()'s; now: monotonic s)."""
        if not self.paused:
            return []
        dropped = self.counts["dropped_paused"]
        return [f"paused (~/pause): {self._pause_means}" + (f"; {dropped} inputs dropped paused" if dropped else "")]

    def diagnostic_values(self) -> dict[str, str]:
        """Values beside the counts on /diagnostics (override)."""
        return {}

    def publish_diagnostics(self) -> None:
        now = time.monotonic()
        if self.active:
            for topic, silent_s in self.health.silent(now).items():
                self.log_limited(f"silent {topic}", self.health.input_timeout_s, f"no input on {topic} for "
                                 f"{silent_s:.0f} s (input_timeout_s {self.params['input_timeout_s']})")
            problems = self.health_problems(now)
        else:
            problems = ["inactive (lifecycle): inputs are ignored until it is activated"]
        health = self.health.status(now, dict(self.counts), problems, watch_silence=self.active)
        health.values.update(self.diagnostic_values())
        status = rosmsg.diagnostic_status(self.get_fully_qualified_name(), health.values, level=health.level,
                                          message=health.message)
        self._diagnostics.publish(rosmsg.serialize(rosmsg.diagnostic_array([status], self.now_ns())))


# While a SLAM node waits for the calibration, it says so this often (s).
CALIBRATION_LOG_S = 5.0


class SlamNode(CountingNode):
    """Adds `config` (a SLAM YAML file) and the rig from `calibration_topic`.

    Inputs that need the rig are subscribed with `subscribe_with_rig`: what arrives before the
    calibration is held (up to `max_held_before_calibration`) and handled once it is there.
    The calibration is latched, but DDS discovery runs per pair of nodes: under load a node
    can match the tracker (and get its first tracked frame) seconds before it matches
    rig_driver, and a lockstep replay would wait for ever on a frame dropped for that."""

    BASE_PARAMETERS = {**CountingNode.BASE_PARAMETERS, **SLAM_PARAMETERS}
    PARAMETER_NAMESPACES = (slam_settings.PREFIX,)
    rig: Rig | None = None
    _nice_given = 0
    _settings: slam_settings.SlamSettingsParameters | None = None
    replica: MapReplica | None = None

    def configure_node(self) -> None:
        super().configure_node()
        self._lower_priority(int(self.params["nice"]))
        try:
            config = SlamConfig.load(self.params["config"]) if self.params["config"] else SlamConfig()
        except ConfigError as exc:
            raise SystemExit(str(exc)) from exc
        self.config = slam_settings.with_overrides(config, self._parameter_overrides)
        if self._settings is None:
            self._settings = slam_settings.SlamSettingsParameters(self, self.lifecycle)
        self._settings.publish(self.config)
        # Free-running, the tracker and the mapper compute at once (gs_loop mostly waits for
        # them): each starts on half the cores, and with `threads: 0` follows what is free
        # (in lockstep they take turns, and each then gets every core).
        self.torch_threads = apply_threads(self.config, sharing=2)
        self.core_share = CoreShare.for_config(self.config, on_change=self._threads_changed)
        self.get_logger().info(f"torch threads: {self.torch_threads} (threads {self.config.threads} in the config"
                               f"{': following the free cores' if self.core_share.enabled else ''})")
        self.rig = None
        self._held: deque = deque()
        # Latched and sent once: taken in any state, or an inactive node would never get it.
        self._calibration_sub = self.create_subscription(message_type(names.STRING_TYPE),
                                                         self.params["calibration_topic"], self._on_calibration,
                                                         LATCHED_QOS, raw=True, any_state=True)

    def _lower_priority(self, wanted: int) -> None:
        """Niceness only rises for an unprivileged process, and os.nice adds: a node configured
        again (lifecycle) moves by the difference to what it was given, never below its start."""
        step = wanted - self._nice_given
        if step > 0:
            os.nice(step)
            self._nice_given = wanted
            self.get_logger().info(f"scheduling niceness +{wanted}: the CPU goes to other work first")

    def work_window(self):
        share = getattr(self, "core_share", None)
        return share.working() if share is not None else contextlib.nullcontext()

    def _threads_changed(self, threads: int, others_cores: float) -> None:
        self.torch_threads = threads
        self.counts["torch_threads_changed"] += 1
        self.get_logger().info(f"torch threads: {threads} (other work took {others_cores:.2f} of "
                               f"{self.core_share.cores} cores while this node computed)")

    def cleanup_node(self) -> None:
        self.rig = self.replica = None
        self._held = deque()
        super().cleanup_node()

    def _on_calibration(self, data: bytes) -> None:
        """The first valid calibration is latched: a rig cannot change under a map, and a
        different one later (from anyone on the domain) is refused and counted. With a key
        (gs_conversions.authentication), only rig_driver's counts: a rival latched before
        the run is refused however early it came."""
        if len(data) > MAX_CALIBRATION_BYTES:
            self.drop("bad_calibration", f"{len(data)} bytes (at most {MAX_CALIBRATION_BYTES})")
            return
        try:
            text = rosmsg.deserialize(data, names.STRING_TYPE).data
            rig = Rig.from_yaml(text, "calibration topic")
        except (CalibrationError, ValueError) as exc:
            self.drop("bad_calibration", str(exc))
            return
        if not self.auth.verify_text(text):
            self.drop("unauthenticated", f"a calibration not signed under this run's key ({KEY_ENV}): not from "
                                         f"this suite's rig_driver; refused")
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

    def health_problems(self, now: float) -> list[str]:
        """Waiting for the calibration: logged every CALIBRATION_LOG_S, a warning after input_timeout_s."""
        problems = super().health_problems(now)
        if self.rig is not None:
            return problems
        waited = now - self.health.started
        topic = self._calibration_sub.topic_name
        self.log_limited("waiting for calibration", CALIBRATION_LOG_S,
                         f"waiting for the rig calibration on {topic} ({waited:.0f} s; rig_driver latches it)",
                         info=True)
        timeout = self.health.input_timeout_s
        return problems + ([f"no calibration on {topic} for {waited:.0f} s"] if 0 < timeout <= waited else [])

    def subscribe_with_rig(self, msg_type: str, topic: str, callback, qos, hold: bool = True,
                           expected: bool = False):
        """A raw subscription whose callback runs only once the rig is known (see the class);
        hold=False drops what comes before (live sensor data is stale by then). expected: see
        CountingNode.create_subscription."""
        def hold_or_handle(data: bytes) -> None:
            if self.rig is not None:
                callback(data)
            elif hold and len(self._held) < int(self.params["max_held_before_calibration"]):
                self._held.append((callback, data))
                self.counts["held_for_calibration"] += 1
            else:
                self.drop("no_calibration", f"{topic}: no rig calibration yet"
                          + (f" and {len(self._held)} inputs already held" if hold else ""))
        return self.create_subscription(message_type(msg_type), topic, hold_or_handle, qos, raw=True,
                                        expected=expected)

    def parse_tracked_frame(self, data: bytes, handled: dict, in_order: bool = True):
        """(message, RigFrameData, T_world_rig) of a TrackedFrame, or None (counted) if unusable
        or, with in_order, not newer than every frame in `handled` (by index: a resend, or out
        of order; without, the caller sorts them out)."""
        try:
            msg = rosmsg.deserialize(data, names.TRACKED_FRAME_TYPE)
            frame, _ = rosmsg.rig_frame_from_msg(msg.frame, self.rig)
            T = rosmsg.pose_from_msg(msg.pose)
            if in_order and handled and frame.index <= max(handled):
                self.drop("out_of_order", f"frame {frame.index} after frame {max(handled)}")
                return None
            return msg, frame, T
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, str(exc))
        except Exception as exc:          # a message rosbags cannot decode at all
            self.drop("undecodable", str(exc))
        return None

    def vetted_loop_closure(self, data: bytes, reference: dict, limits: CorrectionLimits = CorrectionLimits(),
                            strict: bool = False) -> LoopClosureResult | None:
        """A LoopClosure message as a result this node may apply, held to `reference` (the
        poses it has, by index): None, counted, where it does not decode or would move a frame
        further than a drift can (gs_core.loop.plausibility); None, uncounted, where the loop
        was refused upstream. strict: every frame it names must be in `reference` (the map's
        owner); else the frames this node does not have are left out of the check."""
        try:
            result = rosmsg_map.loop_result_from_msg(rosmsg.deserialize(data, names.LOOP_CLOSURE_TYPE))
        except rosmsg.MessageError as exc:
            self.drop(exc.reason, f"loop closure: {exc}")
            return None
        if not result.accepted:
            return None
        poses = result.poses if strict else {i: T for i, T in result.poses.items() if i in reference}
        why = implausible_correction(poses, reference, limits) if poses or strict else None
        if why is None and result.loop_edge is not None:      # an edge past any room is no edge
            why = implausible_correction({0: result.loop_edge.T_ij}, {0: np.eye(4)},
                                         CorrectionLimits(100.0, 180.0, 100.0))
        if why is not None:
            self.drop("implausible_loop", f"loop closure {result.partner}-{result.frame} refused: {why}")
            return None
        return result

    def keep_replica(self, device, on_update=None) -> MapReplica:
        """Follow the mapper's /map/updates into a replica; a missed update asks for a resync.
        on_update(message) runs after each applied update. Parameter replica_out: on
        shutdown, the replica is written there (PLY), for checks: declared by the node, from
        REPLICA_PARAMETERS, so that it is known when the overrides are checked."""
        self.replica = MapReplica(device)
        self._resync_requested = False
        self._resync = self.create_publisher(message_type(names.STRING_TYPE), names.MAP_RESYNC_TOPIC, RELIABLE_QOS)
        self._on_replica_update = on_update
        self.create_subscription(message_type(names.MAP_UPDATE_TYPE), names.MAP_UPDATES_TOPIC, self._on_map_update,
                                 MAP_QOS, raw=True)
        return self.replica

    def request_resync(self, why: str) -> None:
        """Ask the mapper for a full snapshot of the map."""
        self.get_logger().warning(f"{why}; asking the mapper for a resync")
        self._resync.publish(rosmsg.serialize(rosmsg.string_msg(self.get_name())))
        self._resync_requested = True
        self.counts["resyncs_requested"] += 1

    def _on_map_update(self, data: bytes) -> None:
        try:
            msg = rosmsg.deserialize(data, names.MAP_UPDATE_TYPE)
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
