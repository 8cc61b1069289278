"""A node with two executor threads takes its messages while a work timer keeps it busy:
rclpy offers due timers before subscriptions, so a work timer that is due again the moment
it ends (the mapper's frame poll, its idle refinement) must not starve the frame input; and a
work callback can take in at once every message waiting in a reader (take_waiting); a
lifecycle node's state is answered while its work runs."""
from __future__ import annotations

import time

from gs_conversions import names
from gs_node.rosutil import RELIABLE_QOS, message_type


def test_a_busy_work_timer_leaves_the_subscription_its_turn(ros):
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from gs_node.node_base import CountingNode
    ros()
    node = CountingNode("fairness_test", {})
    sender = rclpy.create_node("fairness_sender")
    executor = MultiThreadedExecutor(num_threads=2)
    try:
        received, busy_runs = [], []

        def busy():               # longer than its period: under a fixed rate it is always due
            busy_runs.append(1)
            time.sleep(0.2)
        string = message_type(names.STRING_TYPE)
        node.create_subscription(string, "fairness_in", lambda msg: received.append(msg.data), RELIABLE_QOS)
        node.create_timer(0.02, busy)
        publisher = sender.create_publisher(string, "fairness_in", RELIABLE_QOS)
        executor.add_node(node)
        executor.add_node(sender)
        deadline = time.monotonic() + 10.0
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        sent = [f"m{k}" for k in range(5)]
        for text in sent:
            publisher.publish(string(data=text))
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
        deadline = time.monotonic() + 10.0
        while len(received) < len(sent) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert len(busy_runs) >= 5           # the timer did keep the work group busy
        assert received == sent
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        sender.destroy_node()


def test_a_work_callback_takes_in_every_message_waiting_in_the_reader(ros):
    """take_waiting, as the mapper calls it before choosing the next frame: every message sent
    so far is handled (with the subscription's checks and counts), none is left in DDS."""
    import rclpy

    from gs_node.node_base import CountingNode
    ros()
    node = CountingNode("take_waiting_test", {})
    sender = rclpy.create_node("take_waiting_sender")
    try:
        received = []
        string = message_type(names.STRING_TYPE)
        subscription = node.create_subscription(string, "take_waiting_in", lambda msg: received.append(msg.data),
                                                RELIABLE_QOS)
        publisher = sender.create_publisher(string, "take_waiting_in", RELIABLE_QOS)
        deadline = time.monotonic() + 10.0
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        sent = [f"m{k}" for k in range(6)]
        for text in sent:
            publisher.publish(string(data=text))
        taken, deadline = 0, time.monotonic() + 10.0
        while taken < len(sent) and time.monotonic() < deadline:     # delivery over loopback
            taken += node.take_waiting(subscription)
            time.sleep(0.01)
        assert taken == len(sent) and received == sent
        assert node.take_waiting(subscription) == 0
    finally:
        node.destroy_node()
        sender.destroy_node()


def test_a_lifecycle_nodes_state_is_answered_while_its_work_runs(ros):
    """get_state reads only the state machine: it answers beside long work (a transition, which
    builds and destroys what the work uses, still waits for it)."""
    import threading

    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from gs_node.node_base import CountingNode
    ros(["-p", "lifecycle:=true"])
    node = CountingNode("lifecycle_state_test", {})
    probe = rclpy.create_node("lifecycle_state_probe")
    executor = MultiThreadedExecutor(num_threads=2)
    try:
        assert node._service_change_state.callback_group is node.work_group
        working, runs_done = threading.Event(), []

        def long_work():
            working.set()
            time.sleep(3.0)
            runs_done.append(1)
        node.create_timer(0.05, long_work, any_state=True)
        get_state = message_type("lifecycle_msgs/srv/GetState")
        client = probe.create_client(get_state, "/lifecycle_state_test/get_state")
        executor.add_node(node)
        executor.add_node(probe)
        deadline = time.monotonic() + 10.0
        while not (client.service_is_ready() and working.is_set()) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert working.is_set()
        runs_before = len(runs_done)
        future = client.call_async(get_state.Request())
        while not future.done() and time.monotonic() < deadline + 10.0:
            executor.spin_once(timeout_sec=0.05)
        assert future.done() and future.result().current_state.label == "unconfigured"
        assert len(runs_done) == runs_before          # answered while that run of the work went on
    finally:
        executor.shutdown(timeout_sec=5.0)
        node.destroy_node()
        probe.destroy_node()
