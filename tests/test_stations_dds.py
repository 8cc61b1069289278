"""A survey through the node suite: two stations' bags replayed by rig_driver one after the
other (RigFrame.station 0, then 1), the second registered by gs_mapper's ~/register_station
around the base odometry's prior, tracked from there into the one map, and map -> odom
set from the odometry (REP-105); against `rigsplat run` of the same two bags."""
import json

import numpy as np
import pytest

from gs_conversions.bagio import write_bag
from gs_core.config import SlamConfig
from gs_core.geometry import invert
from gs_core.sources import simulated
from gs_core.survey import run_stations
from gs_conversions.sources import from_path
from rigsplat.launch import launch
from tests.test_stations import SECOND_STATION, SMALL

ROUTE = ((0.0, 0.0, 0.0), SECOND_STATION)


@pytest.fixture(scope="module")
def survey(tmp_path_factory, ros_domain_id):
    root = tmp_path_factory.mktemp("survey")
    bags, truth = [], []
    for k, station in enumerate(ROUTE):
        source = simulated("room", 15.0, "n1", 25, 80, 60, station=station, start_s=100.0 * k,
                           route=ROUTE[:k], odometry_drift=0.03)
        bags.append(root / f"station{k}")
        write_bag(bags[-1], source.rig, source.frames(), T_odom_mount=source.T_odom_base)
        truth += [frame.T_world_rig_gt for frame in source.frames()]
    config = {**SMALL, "threads": 1, "mapping": {"refine_end_iterations": 50}}
    (root / "small.yaml").write_text(json.dumps(config))
    result = launch({"source": "bag", "path": str(bags[0]), "station_paths": str(bags[1]),
                     "station_head_deg": SlamConfig().stations.register_span_deg}, root / "dds", lockstep=True,
                    config=str(root / "small.yaml"), expected_frames=50, progress=False, timeout_s=900,
                    domain_id=ros_domain_id)
    offline = run_stations([from_path(bag) for bag in bags], root / "offline", SlamConfig.from_dict(config),
                           progress=False)
    return root, result, offline, np.stack(truth)


def test_the_second_station_is_registered_around_the_odometry_and_tracked_into_the_one_map(survey):
    root, result, offline, truth = survey
    out = root / "dds"
    assert result["frames_acknowledged"] == 50
    stations = json.loads((out / "stations.json").read_text())
    assert [(s["station"], s["registered"], s["first_index"], s["frames"]) for s in stations] == \
        [(0, True, 0, 25), (1, True, 25, 25)]
    assert stations[1]["method"] == "around the prior"
    # As `rigsplat run` of the two bags registers it: the same frames against the same map,
    # the first turn's loop closed first in both (measured: overlap 77.28 % and residual
    # 16.7 mm in both).
    assert offline["stations"][1]["method"] == "around the prior"
    assert stations[1]["overlap"] == pytest.approx(offline["stations"][1]["overlap"], abs=0.005)
    assert len((out / "trajectory_station_1.txt").read_text().splitlines()) == 1 + 25
    for station in stations:                          # a panorama from each station's centre
        assert all((out / name).exists() for name in station["panorama"])
        assert station["panorama_psnr_db_keyframes"] > 22.0, station
    counts = json.loads((out / "gs_tracker.counts.json").read_text())
    assert counts.get("stations_registered") == 1 and not counts.get("stations_not_registered"), counts
    keyframes = [int(v) for v in (out / "keyframes.txt").read_text().split()]
    assert any(k < 25 for k in keyframes) and any(k >= 25 for k in keyframes)


def test_the_survey_over_dds_is_as_accurate_as_offline(survey):
    from gs_core.dataset import read_trajectory
    root, _, offline, truth = survey
    _, poses = read_trajectory(root / "dds" / "trajectory.txt")
    _, offline_poses = read_trajectory(root / "offline" / "trajectory.txt")
    assert len(poses) == len(offline_poses) == 50
    errors = np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    offline_errors = np.linalg.norm(offline_poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    # Measured: 0.26 cm RMS against 0.30 offline (the loops of the second turn close at other
    # frames over DDS).
    assert np.sqrt(np.mean(errors ** 2)) < 1.5 * np.sqrt(np.mean(offline_errors ** 2)) + 0.002
    assert errors.max() < 0.02


def test_map_to_odom_makes_odom_to_mount_the_base_odometrys_reading_at_the_new_station(survey):
    from gs_core.dataset import read_trajectory
    root, _, _, _ = survey
    station = from_path(root / "station1")
    T_map_odom = np.array(json.loads((root / "dds" / "live.json").read_text())["T_map_odom"])
    _, poses = read_trajectory(root / "dds" / "trajectory_live.txt")
    last = list(station.frames())[-1]
    # odom -> mount as published for the last frame (a loop closure since moved map -> odom
    # so that it stays so): the robot's reading, not the tracker's own path across the move.
    T_odom_mount = invert(T_map_odom) @ station.rig.base_pose(poses[-1], last.motor_angle)
    assert np.linalg.norm(T_odom_mount[:3, 3] - station.T_odom_base[:3, 3]) < 0.02
