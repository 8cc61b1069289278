"""gs_core.live: the newest frame first, the skipped ones afterwards, every frame posed.
And the mapper's choice of the next frame by coverage."""
import numpy as np
import pytest
import torch

from gs_core.config import SlamConfig
from gs_core.coverage import next_to_map
from gs_core.geometry import rotation_about_axis
from gs_core.live import AFTERWARDS, LIVE, LiveTracker
from gs_core.pipeline import FrameTracker
from gs_core.sources import simulated


def error_cm(T, truth):
    return 100 * float(np.linalg.norm((np.linalg.inv(truth) @ T)[:3, 3]))


@pytest.fixture(scope="module")
def frames():
    source = simulated("room", 3.0, "n1", 14, 320, 240, 0)
    return source.rig, list(source.frames())


def test_bursts_are_tracked_newest_first_and_the_skipped_frames_afterwards(frames):
    rig, sequence = frames
    live = LiveTracker(FrameTracker(rig, SlamConfig(), torch.device("cpu")))
    order, poses = [], {}

    def drain(afterwards):
        while (job := live.take(timeout=0.0, afterwards=afterwards)) is not None:
            T0 = job.frame.T_world_rig_gt if not live.anchors else None
            poses[job.frame.index] = live.track(job, None, T0).T_world_rig
            order.append((job.frame.index, job.mode))

    # the rig delivers bursts faster than tracking: 0; 1-4; 5-9; 10-13
    for burst in ([0], [1, 2, 3, 4], [5, 6, 7, 8, 9], [10, 11, 12, 13]):
        for k in burst:
            assert live.offer(sequence[k], payload=k) is None
        drain(afterwards=False)
    assert order == [(0, LIVE), (4, LIVE), (9, LIVE), (13, LIVE)]
    assert live.offer(sequence[9]) == "duplicate"
    drain(afterwards=True)
    # each gap filled from both ends: first what is one tracking from a live frame, then two
    assert [i for i, mode in order if mode == AFTERWARDS] == [1, 3, 5, 8, 10, 12, 2, 6, 7, 11]
    assert sorted(poses) == list(range(14))
    for k, T in poses.items():          # 12 degrees between live frames, yet every pose is right
        assert error_cm(T, sequence[k].T_world_rig_gt) < 0.1, k
    assert live.counts["tracked_live"] == 4 and live.counts["tracked_afterwards"] == 10
    assert len(live.latencies_s) == 4 and live.pending == 0


def test_waiting_frames_are_bounded_by_giving_up_the_oldest_skipped(frames):
    rig, sequence = frames
    live = LiveTracker(FrameTracker(rig, SlamConfig(), torch.device("cpu")), waiting_limit=3)
    for k in range(6):
        live.offer(sequence[k])
    assert live.pending == 3 and live.counts["not_kept"] == 3
    assert live.take(timeout=0.0).frame.index == 5          # the newest is never the one given up


def test_the_mapper_maps_the_frame_furthest_from_every_mapped_one_first():
    def pose(degrees):
        T = np.eye(4)
        T[:3, :3] = rotation_about_axis(np.array([0.0, 1.0, 0.0]), np.radians(degrees))
        return T
    mapped = {0: pose(0), 1: pose(3)}
    waiting = {k: (None, None, pose(3 * k)) for k in (2, 3, 30, 60, 61)}
    assert next_to_map(waiting, mapped, "coverage") == 60        # 180 degrees from both
    assert next_to_map(waiting, mapped, "arrival") == 2
    assert next_to_map(waiting, {}, "coverage") == 2
    near = {k: (None, None, pose(3 * k)) for k in (4, 2, 5)}    # arrived 4, 2, 5: all within 12 degrees
    assert next_to_map(near, mapped, "coverage", min_gap_deg=30.0) == 4       # no gap to fill: arrival
    assert next_to_map(near, mapped, "coverage") == 5            # without the threshold: the furthest
