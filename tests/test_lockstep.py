"""The tracker's lockstep gate and its map -> odom re-basing, without DDS (gs_core.lockstep,
gs_core.odometry): times and stamps are plain arguments here."""
import numpy as np
import pytest

from gs_core.geometry import invert, make_transform, rotation_about_axis
from gs_core.lockstep import LockstepGate
from gs_core.odometry import MapOdometry, carried_along

TIMEOUT = 30.0


def gate(min_consumers=0, started=0.0, give_ups=None):
    return LockstepGate(TIMEOUT, min_consumers, started, None if give_ups is None else give_ups.append)


def track(g, frame, now):
    """What the tracker does with a released frame: it goes out, its update is awaited."""
    g.tracked(frame, now)
    return frame


# --- the gate ---------------------------------------------------------------------------------
def test_a_frame_waits_for_the_update_of_the_one_before():
    g = gate()
    assert track(g, g.offer(100, matched=2, now=0.0), 0.0) == 100        # nothing awaited: straight out
    assert g.offer(200, 2, 0.1) is None and g.offer(300, 2, 0.2) is None   # frame 100's update not yet in
    assert g.update(999, full=False) is None                               # another frame's update
    assert g.update(100, full=False) == 200                                # frame 100's own update
    assert g.awaiting is None
    track(g, 200, 0.3)
    assert g.release(2, 0.4) is None                                       # 300 still waits for 200's
    assert g.update(200, full=False) == 300
    assert list(g.pending) == []


def test_updates_that_say_nothing_about_the_awaited_frame_release_nothing():
    g = gate()
    track(g, g.offer(100, 0, 0.0), 0.0)
    assert g.offer(200, 0, 0.1) is None
    for stamp, full in ((5, False), (5, True), (101, False), (99, True)):   # loop closures, other snapshots
        assert g.update(stamp, full) is None
    assert g.awaiting == 100 and list(g.pending) == [200]
    assert g.update(100, False) == 200


def test_frames_go_out_in_the_order_they_came():
    g = gate(min_consumers=2, started=0.0)
    assert g.offer(1, matched=0, now=0.0) is None
    assert g.offer(2, matched=1, now=0.5) is None
    assert g.offer(3, matched=2, now=1.0) == 1          # the consumers are there: the oldest first
    track(g, 1, 1.0)
    assert g.update(1, False) == 2
    track(g, 2, 1.1)
    assert g.update(2, False) == 3


def test_the_first_frame_waits_for_the_consumers_until_the_timeout():
    give_ups = []
    g = gate(min_consumers=2, started=10.0, give_ups=give_ups)
    assert g.offer(1, matched=1, now=11.0) is None
    assert g.release(1, 10.0 + TIMEOUT) is None          # not yet past the timeout
    assert give_ups == []
    assert g.release(1, 10.0 + TIMEOUT + 0.1) == 1       # given up waiting: tracking anyway, said once
    assert give_ups == [1]
    track(g, 1, 41.0)
    assert g.update(1, False) is None and g.consumers_ready(0, 42.0) and give_ups == [1]


def test_consumers_that_matched_once_stay_counted():
    g = gate(min_consumers=2)
    assert g.consumers_ready(2, 0.0)
    assert g.consumers_ready(0, 1.0)                     # a consumer gone since: frames still go out


def test_the_watchdog_fires_after_the_timeout_and_its_snapshot_releases_the_next_frame():
    g = gate()
    track(g, g.offer(100, 0, 0.0), 5.0)
    assert g.offer(200, 0, 6.0) is None
    assert not g.overdue(5.0 + TIMEOUT - 0.01)
    assert g.update(7, full=True) is None                # a snapshot nobody asked for this frame
    assert g.overdue(5.0 + TIMEOUT)                      # resend frame 100, ask for a snapshot
    assert not g.overdue(5.0 + TIMEOUT + 1.0)            # and not again at once
    assert g.overdue(5.0 + 2 * TIMEOUT)                  # but again a timeout later
    assert g.update(8, full=False) is None               # a delta is no answer
    assert g.update(8, full=True) == 200                 # the snapshot asked for: the mapper has all it will


def test_the_watchdog_is_quiet_with_nothing_awaited():
    g = gate()
    assert not g.overdue(1e9)
    track(g, g.offer(1, 0, 0.0), 0.0)
    assert g.update(1, False) is None
    assert not g.overdue(1e9)


# --- map -> odom --------------------------------------------------------------------------------
def _pose(x, yaw_deg):
    return make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.deg2rad(yaw_deg)),
                          np.array([x, 0.1 * x, 0.0]))


def _odometry(n=6):
    odometry = MapOdometry()
    for i in range(n):
        odometry.add(i, 1000 + i, _pose(0.1 * i, 5.0 * i))
    return odometry


def test_before_any_loop_odom_is_the_map():
    odometry = _odometry()
    stamp, T = odometry.last
    assert stamp == 1005 and odometry.last_index == 5
    np.testing.assert_allclose(odometry.odom_rig(T), T)


def test_a_loop_closure_moves_map_to_odom_and_keeps_odom_to_rig_and_gives_map_to_rig():
    odometry = _odometry()
    odom_rig_before = odometry.odom_rig(odometry.last[1])
    shift = _pose(0.05, 2.0)
    loop = {i: shift @ odometry.path[i][1] @ _pose(0.001 * i, 0.1 * i) for i in (0, 2, 3)}   # frames 4, 5 unseen
    correction = odometry.correct(loop)
    np.testing.assert_allclose(correction, loop[3] @ invert(_pose(0.3, 15.0)), atol=1e-12)
    for i in (0, 2, 3):
        np.testing.assert_allclose(odometry.path[i][1], loop[i], atol=1e-12)          # as the loop says
    for i in (4, 5):                     # tracked since: as the newest frame the loop names
        np.testing.assert_allclose(odometry.path[i][1], correction @ _pose(0.1 * i, 5.0 * i), atol=1e-12)
    # between two named frames, one apart each: as the newer of them
    np.testing.assert_allclose(odometry.path[1][1], loop[2] @ invert(_pose(0.2, 10.0)) @ _pose(0.1, 5.0), atol=1e-12)
    assert [odometry.path[i][0] for i in range(6)] == [1000 + i for i in range(6)]    # stamps kept
    T_map_rig = odometry.last[1]
    np.testing.assert_allclose(odometry.odom_rig(T_map_rig), odom_rig_before, atol=1e-12)    # no jump
    np.testing.assert_allclose(odometry.T_map_odom @ odom_rig_before, T_map_rig, atol=1e-12)  # map -> rig
    assert not np.allclose(odometry.T_map_odom, np.eye(4))


def test_frames_a_correction_does_not_name_move_as_their_nearest_named_frame():
    before = {i: _pose(0.1 * i, 5.0 * i) for i in (0, 10, 20)}
    after = {0: before[0], 10: _pose(0.01, 1.0) @ before[10], 20: _pose(0.03, 2.0) @ before[20],
             30: np.eye(4)}                  # 30 had no pose before: it moves nothing along
    others = {4: _pose(0.4, 20.0), 16: _pose(1.6, 80.0), 25: _pose(2.5, 125.0), 35: _pose(3.5, 175.0)}
    moved = carried_along(before, after, others)
    np.testing.assert_allclose(moved[4], others[4], atol=1e-12)                    # near 0, which stayed
    for i in (16, 25, 35):                                                          # near 20
        np.testing.assert_allclose(moved[i], _pose(0.03, 2.0) @ others[i], atol=1e-12)
    assert carried_along({}, after, others) == {}


def test_a_loop_closure_of_frames_not_on_the_path_changes_nothing():
    odometry = _odometry()
    before = {i: T.copy() for i, T in odometry.poses.items()}
    assert odometry.known({7: np.eye(4), 9: np.eye(4)}) == []
    assert odometry.correct({7: _pose(1.0, 30.0)}) is None
    assert all(np.array_equal(odometry.poses[i], before[i]) for i in before)
    np.testing.assert_array_equal(odometry.T_map_odom, np.eye(4))
    assert MapOdometry().correct({0: np.eye(4)}) is None


@pytest.mark.parametrize("loops", [1, 3])
def test_successive_loop_closures_keep_odom_continuous(loops):
    odometry = _odometry()
    for k in range(loops):
        odom_rig_before = odometry.odom_rig(odometry.last[1])
        odometry.correct({0: _pose(0.01 * (k + 1), 1.0 + k) @ odometry.path[0][1],
                          4: _pose(-0.02, 3.0) @ odometry.path[4][1]})
        np.testing.assert_allclose(odometry.odom_rig(odometry.last[1]), odom_rig_before, atol=1e-12)
        odometry.add(6 + k, 2000 + k, odometry.last[1] @ _pose(0.1, 5.0))
