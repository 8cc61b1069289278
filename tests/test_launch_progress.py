"""What the launcher counts as still to come, from the acks and the nodes' /diagnostics; what
it says of a node that exited with an error."""
from rigsplat.launch import _Watcher, exit_causes


def _watcher(acked: int, tracker: dict[str, int], mapper: dict[str, int] | None = None) -> _Watcher:
    watcher = _Watcher.__new__(_Watcher)          # no rclpy node: frames_left reads these alone
    watcher.acked = acked
    watcher.node_values = {"gs_tracker": {k: str(v) for k, v in tracker.items()},
                           "gs_mapper": {k: str(v) for k, v in (mapper or {}).items()}}
    return watcher


def test_frames_received_and_not_acknowledged_are_still_to_come():
    assert _watcher(36, {"frames_received": 40}).frames_left() == 4
    assert _watcher(36, {"frames_received": 40, "frames_not_kept": 4}).frames_left() == 0
    assert _watcher(40, {"frames_received": 40, "frames_waiting": 0}, {"frames_waiting": 2}).frames_left() == 2


def test_a_frame_the_tracker_failed_on_is_not_waited_for():
    # No mapper will acknowledge it: waiting for it held a run for the whole no-progress timeout.
    assert _watcher(39, {"frames_received": 40, "frames_failed": 1}).frames_left() == 0


def test_a_node_that_exited_with_an_error_is_named_with_the_end_of_its_log(tmp_path):
    (tmp_path / "rig_driver.log").write_text("[INFO] starting\n[ERROR] [rig_driver]: no camera_info on "
                                             "/cam_up/color/camera_info in 10 s\n")
    lines = exit_causes({"gs_tracker": 0, "rig_driver": 1, "gs_mapper": None, "gs_loop": -9}, tmp_path)
    assert len(lines) == 2
    assert lines[0].startswith("rig_driver exited with code 1; ") and "no camera_info on /cam_up" in lines[0]
    assert lines[1].startswith("gs_loop exited with code -9; see ") and "gs_loop.log" in lines[1]
