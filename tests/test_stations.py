"""Several stations, one map: a later station's first frame registered against the map without
odometry, a wrong prior corrected, a station elsewhere refused, a station's panorama, and a
survey of two stations run into one map with a loop across them."""
import copy
import dataclasses
import json

import numpy as np
import pytest

from gs_core.config import SlamConfig
from gs_core.geometry import invert, make_transform
from gs_core.loop import Edge, PoseGraph, odometry_edges
from gs_core.sources import simulated

pytestmark = pytest.mark.usefixtures("one_torch_thread")
# 80x60 at 15 degrees a frame, as test_loop's turns; tau_t as half a turn.
SMALL = {"loop": {"tau_t": 12, "min_history_hits": 200}}
SECOND_STATION = (0.8, -0.6, 40.0)


def _station(station, frames=25, scene="room", start_s=100.0):
    return simulated(scene, 15.0, "n1", frames, 80, 60, station=station, start_s=start_s)


@pytest.fixture(scope="module")
def first_station():
    from gs_core.runner import SequenceRun
    source = _station((0.0, 0.0, 0.0), start_s=0.0)
    run = SequenceRun(source.rig, SlamConfig.from_dict(SMALL))
    for frame in source.frames():
        run.step(frame)
    return run


def _first_frames(source, count=9, index=1000):
    """The station's first frames, numbered on from `index`: 9 at 15 degrees a frame are the
    first 120 degrees of its turn, which stations.register_span_deg registers together."""
    return [dataclasses.replace(frame, index=index + k) for k, frame in zip(range(count), source.frames())]


def _error(T_true, T):
    relative = invert(T_true) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(relative[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(relative[:3, 3])), float(angle)


def test_the_simulated_station_stands_where_it_is_told_and_turns_later():
    home, away = _station((0.0, 0.0, 0.0), 2, start_s=0.0), _station(SECOND_STATION, 2)
    a, b = next(iter(home.frames())), next(iter(away.frames()))
    np.testing.assert_allclose((b.T_world_rig_gt[:3, 3] - a.T_world_rig_gt[:3, 3])[:2],
                               [0.8, -0.6], atol=0.2)                # the arm turns with the stand
    turned = invert(a.T_world_rig_gt) @ b.T_world_rig_gt
    assert np.degrees(np.arctan2(turned[1, 0], turned[0, 0])) == pytest.approx(40.0, abs=1.0)
    assert b.timestamp - a.timestamp == pytest.approx(100.0)


def test_a_later_station_is_registered_without_odometry(first_station):
    slam = copy.deepcopy(first_station.slam)
    frames = _first_frames(_station(SECOND_STATION))
    registration = slam.register_station(1, frames)
    assert registration.registered and registration.method == "global search", registration.summary()
    assert registration.index == 1000 and registration.frames == 3
    metres, degrees = _error(frames[0].T_world_rig_gt, registration.T_world_rig)
    assert metres < 0.005 and degrees < 0.2, (metres, degrees)     # measured 0.14 cm
    # Measured 0.77: the later frames see what the first station saw from a metre away.
    assert registration.overlap > 0.6 and registration.runner_up < registration.overlap * 0.9
    assert 1000 in slam.loop_server.proposer.station_starts and slam.frontend.last_index is None


def test_a_station_registered_by_its_first_frame_alone_is_left_off_along_a_plain_view(first_station):
    """The first frames of one station, registered together, pin what the first frame alone
    leaves free; and the last alignment is to the earlier station's own depth, not to renders."""
    frames = _first_frames(_station(SECOND_STATION))
    errors = {}
    for name, stations in {"first frame, renders": {"register_span_deg": 0.0, "frame_references": 0},
                           "three frames, renders": {"frame_references": 0},
                           "three frames, then earlier frames": {}}.items():
        slam = copy.deepcopy(first_station.slam)
        slam.config.stations = dataclasses.replace(slam.config.stations, **stations)
        slam.registrar.config = slam.config.stations
        chosen = frames if slam.config.stations.register_span_deg else frames[:1]
        registration = slam.register_station(1, chosen)
        assert registration.registered, (name, registration.summary())
        errors[name] = _error(frames[0].T_world_rig_gt, registration.T_world_rig)[0]
    # Measured at 80x60: 5.3 cm, 3.6 cm and 0.14 cm.
    assert errors["three frames, then earlier frames"] < 0.5 * min(errors["first frame, renders"],
                                                                   errors["three frames, renders"]), errors


def test_a_prior_half_a_metre_off_is_corrected_not_accepted_and_an_unusable_first_frame_is_passed_over(
        first_station):
    slam = copy.deepcopy(first_station.slam)
    frames = _first_frames(_station(SECOND_STATION))
    frames[0] = dataclasses.replace(frames[0], images={name: image for name, image in frames[0].images.items()
                                                       if name != "up"})
    T_world_base = frames[1].T_world_rig_gt @ invert(slam.rig.motor_transform(frames[1].motor_angle))
    prior = make_transform(np.eye(3), np.array([0.5, 0.0, 0.0])) @ T_world_base
    registration = slam.register_station(1, frames, T_world_base_prior=prior)
    assert registration.registered and registration.method == "around the prior"
    assert registration.index == 1001 and slam.skipped["missing_camera"] == 1
    metres, _ = _error(frames[1].T_world_rig_gt, registration.T_world_rig)
    assert metres < 0.01 and registration.prior_error_m > 0.4


def test_a_pose_out_of_the_priors_reach_is_not_accepted(first_station):
    """With the prior's radius shrunk to 5 cm and the prior 30 cm off, the search stays near
    the prior but its refinement walks to the true pose, out of reach: refused, since the
    odometry rules that pose out (the suite's office, 80x60: a look-alike 1.7 m away)."""
    slam = copy.deepcopy(first_station.slam)
    slam.registrar.config = dataclasses.replace(slam.registrar.config, prior_radius_m=0.05)
    frames = _first_frames(_station(SECOND_STATION))
    T_world_base = frames[0].T_world_rig_gt @ invert(slam.rig.motor_transform(frames[0].motor_angle))
    prior = make_transform(np.eye(3), np.array([0.3, 0.0, 0.0])) @ T_world_base
    registration = slam.register_station(1, frames, T_world_base_prior=prior)
    assert not registration.registered and "prior_radius_m" in registration.reason, registration.summary()
    assert not slam.loop_server.proposer.station_starts


def test_the_odometry_prior_is_the_bases_move_from_where_the_earlier_station_was_tracked(first_station):
    from gs_core.survey import _odometry_prior
    route = ((0.0, 0.0, 0.0),)
    here = simulated("room", 15.0, "n1", 1, 80, 60, station=SECOND_STATION, route=route, odometry_drift=0.0)
    there = simulated("room", 15.0, "n1", 1, 80, 60, odometry_drift=0.0)
    tracked = {"first_index": 0, "registered": True}
    prior = _odometry_prior(first_station, [there], [tracked], here)
    frame = next(iter(here.frames()))
    T_world_base = frame.T_world_rig_gt @ invert(here.rig.motor_transform(frame.motor_angle))
    metres, degrees = _error(T_world_base, prior)
    assert metres < 0.005 and degrees < 0.2, (metres, degrees)     # as well as station 0's first frame is known
    # No reading at the earlier station, or no registered one: nothing to start from.
    blind = dataclasses.replace(there, T_odom_base=None)
    assert _odometry_prior(first_station, [blind], [tracked], here) is None
    assert _odometry_prior(first_station, [there], [{**tracked, "registered": False}], here) is None
    assert _odometry_prior(first_station, [there], [tracked], dataclasses.replace(here, T_odom_base=None)) is None


def test_a_station_the_map_does_not_hold_is_refused(first_station):
    slam = copy.deepcopy(first_station.slam)
    elsewhere = _first_frames(simulated("workshop", 15.0, "n1", 9, 80, 60, start_s=100.0))
    registration = slam.register_station(1, elsewhere)
    assert not registration.registered and registration.T_world_rig is None
    assert registration.reason, registration.summary()
    assert not slam.loop_server.proposer.station_starts          # nothing changed for the run


def test_a_loop_edge_across_stations_is_measured_against_the_images_that_see_the_same_surfaces(first_station):
    from gs_core.image_time import depth_in_color_view
    from gs_core.loop.closure import LoopProposer
    from gs_core.loop.detection import LoopCandidate
    from gs_core.views import frame_views
    slam = first_station.slam
    frame = _first_frames(_station(SECOND_STATION), count=1)[0]
    views = frame_views(slam.rig, depth_in_color_view(slam.rig, frame), slam.device, slam.config.densify.max_depth)
    poses = dict(slam.poses)
    poses[frame.index] = make_transform(np.eye(3), np.array([0.01, -0.006, 0.0])) @ frame.T_world_rig_gt
    candidate = LoopCandidate(frame.index, poses[frame.index], frame.motor_angle, 1.0, 1000, 100, 0.9, 0, views)
    proposer = LoopProposer(slam.rig, slam.config)
    errors = {}
    for name, starts in {"within a station": set(), "across stations": {frame.index}}.items():
        proposer.station_starts = starts
        edge = proposer.loop_edge(candidate, poses, slam.map, slam.loop_server.edge_references)
        assert edge is not None and edge.j == frame.index and edge.i < 25
        errors[name] = _error(frame.T_world_rig_gt, poses[edge.i] @ edge.T_ij)[0]
    # The frame nearest in rotation, a metre away, looks elsewhere; the best-seeing images do
    # not. Measured at 80x60 from 1.2 cm off: 0.34 cm against 0.16 cm.
    assert errors["across stations"] < 0.003 and errors["across stations"] < 0.7 * errors["within a station"], errors


def test_a_stations_panorama_matches_the_frames_it_was_built_from(first_station):
    from gs_core.panorama import Panorama, panorama_psnr, render_panorama, station_centre
    builder, slam = first_station.slam.builder, first_station.slam
    T_world_panorama = station_centre(builder.rig, builder.poses[0], builder.motor_angles[0])
    np.testing.assert_allclose(T_world_panorama[:3, 2], [0, 0, 1], atol=0.02)      # level: up is the axis
    panorama = render_panorama(slam.map, T_world_panorama, 256, backend="cpu")
    assert panorama.rgb.shape == (256, 512, 3) and (panorama.range_m > 0).mean() > 0.5
    keyframes = [k.frame for k in slam.keyframes.keyframes]
    psnr = panorama_psnr(panorama, builder.rig, keyframes, builder.poses, "mid")
    # Measured 27.6 dB at 80x60 (n1 colour noise in the frames); 10 px off, 17.7.
    turned = Panorama(np.roll(panorama.rgb, 10, axis=1), np.roll(panorama.range_m, 10, axis=1), T_world_panorama)
    assert psnr > 24.0 and panorama_psnr(turned, builder.rig, keyframes, builder.poses, "mid") < psnr - 5.0


def test_a_registration_edge_is_as_loose_as_a_registration_and_odometry_stays_tight():
    graph = PoseGraph((0.002, 0.001), (0.005, 0.005), station_sigmas=(0.02, 0.05))
    poses = {i: make_transform(np.eye(3), np.array([0.1 * i, 0.0, 0.0])) for i in range(6)}
    off = make_transform(np.eye(3), np.array([0.0, 0.04, 0.0]))        # 4 cm the chain does not show
    loop = Edge(1, 4, invert(poses[1]) @ off @ poses[4], "loop")
    within = graph.optimise(poses, odometry_edges(poses) + [loop])
    assert loop in within.rejected                                     # 4 cm over 3 odometry links
    across = graph.optimise(poses, odometry_edges(poses, {3}) + [loop])
    assert [e.kind for e in odometry_edges(poses, {3})].count("station") == 1
    assert not across.rejected
    np.testing.assert_allclose(across.poses[4][:3, 3] - poses[4][:3, 3], [0, 0.04, 0], atol=0.005)
    np.testing.assert_allclose(across.poses[1], poses[1], atol=1e-3)   # the station before stays


def test_two_stations_run_into_one_map_with_a_loop_across_them(tmp_path, capsys):
    from gs_core.dataset import DatasetWriter
    from rigsplat.cli import main
    paths = []
    for k, station in enumerate([(0.0, 0.0, 0.0), SECOND_STATION]):
        source = _station(station, start_s=100.0 * k)
        paths.append(tmp_path / f"station{k}")
        with DatasetWriter(paths[-1], source.rig) as writer:
            for frame in source.frames():
                writer.write(frame)
    config = tmp_path / "small.yaml"
    config.write_text(json.dumps({**SMALL, "mapping": {"refine_end_iterations": 50}}))
    out = tmp_path / "survey"
    assert main(["run", *map(str, paths), "--out", str(out), "--config", str(config)]) == 0
    assert "station 1: 25 frames, registered (global search" in capsys.readouterr().out
    stations = json.loads((out / "stations.json").read_text())
    assert [s["registered"] for s in stations] == [True, True] and stations[1]["first_index"] == 25
    assert len((out / "trajectory_station_1.txt").read_text().splitlines()) == 1 + 25
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames_processed"] == 50
    across = [loop for loop in metrics["loops"] if loop["accepted"] and loop["partner"] < 25 <= loop["frame"]]
    assert across, metrics["loops"]
    # Measured: the second station 0.38 cm (its registration alone: 0.14), the survey 0.32 cm;
    # the second station grew the map by nothing net (the room was mapped from the first).
    assert stations[1]["mid_unaligned_rmse_cm"] < 1.0, stations
    assert metrics["trajectory"]["mid_unaligned"]["rmse_m"] < 0.01
    assert stations[1]["gaussians_after"] < 1.3 * stations[0]["gaussians_after"]
    for station in stations:                          # a panorama from each station's centre
        assert station["panorama"] == [f"panorama_station_{station['station']}.png",
                                       f"panorama_station_{station['station']}_range.png"]
        assert all((out / name).exists() for name in station["panorama"])
        assert station["panorama_psnr_db_keyframes"] > 22.0, station


def test_a_survey_is_calibrated_once_from_its_first_station():
    from gs_core.sim.effects import CameraEffects
    from gs_core.survey import one_calibration
    vignetted = CameraEffects(vignetting=0.35)
    sources = [simulated("room", 15.0, None, 20, 80, 60, station=station, start_s=100.0 * k, effects=vignetted)
               for k, station in enumerate([(0.0, 0.0, 0.0), SECOND_STATION])]
    calibrated = one_calibration(sources, SlamConfig())
    assert all(any(cam.vignetting) for cam in calibrated[0].rig.cameras)   # estimated from the first
    assert calibrated[1].rig == calibrated[0].rig
    assert len(list(calibrated[1].frames())) == 20                         # the second's frames, all of them


def test_a_base_motion_on_the_odometry_starts_a_station_once_the_base_is_at_rest():
    from gs_core.station_marker import StationMarker
    marker = StationMarker(move_m=0.1, move_deg=5.0, settle_s=1.0)
    here, there = np.eye(4), make_transform(np.eye(3), [1.2, 0.3, 0.0])
    marker.reading(0.0, here)
    assert [marker.frame(t) for t in (0.1, 0.2)] == [0, 0]
    marker.reading(0.3, make_transform(np.eye(3), [0.05, 0.0, 0.0]))        # a nudge: the same station
    assert marker.frame(0.4) == 0
    for k, t in enumerate(np.arange(1.0, 3.0, 0.25)):                        # driving on
        marker.reading(t, make_transform(np.eye(3), [0.15 * (k + 1), 0.0, 0.0]))
        assert marker.frame(t + 0.01) is None                                # no station's frame
    marker.reading(3.0, there)
    assert marker.frame(3.5) is None                                         # not at rest long enough
    marker.reading(4.2, there)
    assert marker.frame(4.3) == 1 and marker.frame(4.6) == 1
    np.testing.assert_allclose(marker.latest, there)
    marker.request()                                                         # ~/new_station
    assert marker.frame(5.0) == 2 and marker.frame(5.3) == 2


def test_a_surveys_stations_replay_as_one_stream_numbered_on_with_their_station_and_odometry():
    from gs_core.sources import survey_source
    from gs_core.station_start import FirstTurn
    home = simulated("room", 15.0, None, 3, 80, 60, odometry_drift=0.0)
    away = simulated("room", 15.0, None, 12, 80, 60, station=SECOND_STATION, start_s=100.0,
                     route=((0.0, 0.0, 0.0),), odometry_drift=0.0)
    frames = list(survey_source([home, away]).frames())
    assert [f.index for f in frames] == list(range(15)) and [f.station for f in frames] == [0] * 3 + [1] * 12
    np.testing.assert_allclose(frames[5].T_odom_base, away.T_odom_base)
    turn = FirstTurn(120.0)                   # 15 degrees a frame: complete at the ninth
    assert [turn.add(f) for f in frames[3:12]] == [False] * 8 + [True]
    other = simulated("room", 15.0, None, 2, 80, 60)
    other = dataclasses.replace(other, rig=dataclasses.replace(other.rig, cameras=other.rig.cameras[:2]))
    with pytest.raises(ValueError, match="rigs differ"):
        survey_source([home, other])


def test_launch_with_several_bags_replays_them_as_stations(tmp_path):
    from rigsplat.cli import _launch_source, build_parser
    from tests.test_cli_run import BAG
    args = build_parser().parse_args(["launch", "--bag", str(BAG), str(BAG), "--out", str(tmp_path / "out")])
    source, parameters = _launch_source(args)
    assert parameters["path"] == str(BAG) and parameters["station_paths"] == str(BAG)
    assert parameters["station_head_deg"] == SlamConfig().stations.register_span_deg
    frames = list(source.frames())
    assert source.length == len(frames) == 80 and [f.station for f in frames] == [0] * 40 + [1] * 40
    assert [f.index for f in frames] == list(range(80))
