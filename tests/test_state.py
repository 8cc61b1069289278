"""Saving and resuming the mapper's state (gs_core.state): data only, durable, exact."""
import os

import numpy as np
import pytest
import torch

from gs_core.config import SlamConfig
from gs_core.durable import PARTIAL_SUFFIX, atomic_write, remove_partials
from gs_core.map_sync import MapPublisher
from gs_core.pipeline import MapBuilder
from gs_core.state import STATE_FILE, StateError, load_state, save_state

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def run():
    from gs_core.sources import simulated
    source = simulated("room", 3.0, None, 4, 64, 48)
    frames = list(source.frames())
    config = SlamConfig.from_dict({"mapping": {"iterations": 2, "iterations_keyframe": 2}})
    return source, frames, config


def _builder(run, count):
    source, frames, config = run
    builder = MapBuilder(source.rig, config, torch.device("cpu"))
    for frame in frames[:count]:
        builder.add(frame, frame.T_world_rig_gt)
    return builder


def test_a_resumed_builder_goes_on_exactly_as_the_one_that_saved(run, tmp_path):
    frames = run[1]
    builder = _builder(run, 3)
    publisher = MapPublisher()
    publisher.delta(builder.map_for_tracking)
    save_state(tmp_path, builder, publisher)
    resumed, resumed_publisher = load_state(tmp_path)
    assert resumed_publisher.version == publisher.version == 1
    assert resumed_publisher.delta(resumed.map_for_tracking) is None        # it knows what replicas hold
    assert sorted(resumed.poses) == [0, 1, 2] and len(resumed.keyframes.keyframes) == len(builder.keyframes.keyframes)
    for b in (builder, resumed):
        b.add(frames[3], frames[3].T_world_rig_gt)
    for name in ("means", "log_scales", "colors", "opacity_logits"):
        assert torch.equal(getattr(builder.map, name), getattr(resumed.map, name)), name
    assert torch.equal(builder.map.ids, resumed.map.ids)
    # The resumed optimiser is bound to the resumed map's tensors, not to copies.
    bound = {id(p) for group in resumed.mapper.optimizer.param_groups for p in group["params"]}
    assert bound == {id(p) for p in resumed.map.parameters().values()}


def test_a_resumed_builder_keeps_the_survey_stations_and_their_encoder_anchors(run, tmp_path):
    from gs_core.stations import Registration
    builder = _builder(run, 3)
    T = builder.poses[2]
    builder.stations.append({**Registration(1, True, "global search", T, overlap=0.8).summary(), "first_index": 2})
    builder.start_station(2, T, builder.motor_angles[2])
    save_state(tmp_path, builder, MapPublisher())
    resumed, _ = load_state(tmp_path)
    assert resumed.stations == builder.stations
    assert [first for first, _ in resumed.station_encoders] == [2] and resumed.loop_applier.station_starts == {2}
    np.testing.assert_allclose(resumed.encoder_pose(2), builder.encoder_pose(2), atol=1e-9)


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch pwned",))


def test_a_state_file_that_holds_objects_is_refused_without_running_them(run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.save({"format": 2, "kind": "rigsplat-mapper-state", "builder": _RunsCode()}, tmp_path / STATE_FILE)
    with pytest.raises(StateError, match="could run code"):
        load_state(tmp_path)
    assert not (tmp_path / "pwned").exists()
    # A format 1 state (the objects themselves, pickled) gets the same refusal.
    torch.save({"format": 1, "builder": _builder(run, 1), "publisher": MapPublisher()}, tmp_path / STATE_FILE)
    with pytest.raises(StateError, match="format 1"):
        load_state(tmp_path)
    assert not (tmp_path / "pwned").exists()


def test_missing_corrupt_and_inconsistent_state_files_raise_a_clear_error(run, tmp_path):
    with pytest.raises(StateError, match="no saved mapper state"):
        load_state(tmp_path)
    (tmp_path / STATE_FILE).write_bytes(b"not a state")
    with pytest.raises(StateError, match="cannot read"):
        load_state(tmp_path)
    torch.save({"format": 99}, tmp_path / STATE_FILE)
    with pytest.raises(StateError, match="not a rigsplat mapper state"):
        load_state(tmp_path)
    save_state(tmp_path, _builder(run, 2), MapPublisher())
    state = torch.load(tmp_path / STATE_FILE, weights_only=True)
    state["builder"]["poses"][1][0, 3] = float("nan")
    torch.save(state, tmp_path / STATE_FILE)
    with pytest.raises(StateError, match="non-finite"):
        load_state(tmp_path)


@pytest.mark.parametrize("forge, words", [
    (lambda s: s["publisher"].update(version=2 ** 64 + 1), "map version"),
    (lambda s: s["publisher"].update(tolerance=float("inf")), "publisher tolerance"),
    (lambda s: s["builder"].update(keyframe_visits=float("inf")), "keyframe visits"),
    (lambda s: s["builder"]["timestamps"].update({1: float("nan")}), "timestamp"),
    (lambda s: s["builder"]["timestamps"].update({1: 1e300}), "timestamp"),
])
def test_a_crafted_state_out_of_bounds_is_refused_whole(run, tmp_path, forge, words):
    save_state(tmp_path, _builder(run, 2), MapPublisher())
    state = torch.load(tmp_path / STATE_FILE, weights_only=True)
    forge(state)
    torch.save(state, tmp_path / STATE_FILE)
    with pytest.raises(StateError, match=words):
        load_state(tmp_path)


def test_a_write_killed_half_way_leaves_the_old_file_and_a_partial_that_is_cleaned(tmp_path):
    target = tmp_path / "map.ply"
    target.write_bytes(b"old")

    def dies(handle):
        handle.write(b"half of the new")
        raise KeyboardInterrupt          # what a signal mid-write looks like to Python

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, dies)
    assert target.read_bytes() == b"old" and not list(tmp_path.glob("*" + PARTIAL_SUFFIX))
    # A SIGKILL gives no chance to clean up: the next start does.
    (tmp_path / ("mapper_state.pt" + PARTIAL_SUFFIX)).write_bytes(b"left by a killed save")
    assert [p.name for p in remove_partials(tmp_path)] == ["mapper_state.pt" + PARTIAL_SUFFIX]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply"]


def test_atomic_write_fsyncs_the_file_and_its_folder(tmp_path, monkeypatch):
    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(os.readlink(f"/proc/self/fd/{fd}")), real(fd)))
    atomic_write(tmp_path / "a.txt", lambda h: h.write(b"x"))
    assert synced == [str(tmp_path / ("a.txt" + PARTIAL_SUFFIX)), str(tmp_path)]
    assert np.frombuffer((tmp_path / "a.txt").read_bytes(), np.uint8).tolist() == [ord("x")]


def test_stored_images_are_written_once_and_a_reused_folder_never_lends_another_runs(run, tmp_path):
    first = _builder(run, 3)
    save_state(tmp_path, first, MapPublisher())
    frames_dirs = list(tmp_path.glob("frames-*"))
    assert len(frames_dirs) == 1 and len(list(frames_dirs[0].iterdir())) == 2      # keyframe 0, rand frame 2
    written = {p: p.stat().st_mtime_ns for p in frames_dirs[0].iterdir()}
    save_state(tmp_path, first, MapPublisher())
    assert {p: p.stat().st_mtime_ns for p in frames_dirs[0].iterdir()} == written     # not rewritten
    from gs_core.sources import simulated
    other = simulated("office", 3.0, None, 3, 64, 48)
    second = MapBuilder(other.rig, run[2], torch.device("cpu"))
    for frame in other.frames():
        second.add(frame, frame.T_world_rig_gt)
    save_state(tmp_path, second, MapPublisher())
    loaded, _ = load_state(tmp_path)
    assert np.array_equal(loaded.keyframes.keyframes[0].frame.images["mid"].rgb,
                          second.keyframes.keyframes[0].frame.images["mid"].rgb)
    assert [p.name for p in tmp_path.glob("frames-*")] == [f"frames-{second.state_run}"]
    import shutil
    shutil.rmtree(tmp_path / f"frames-{second.state_run}")
    with pytest.raises(StateError, match="stored images"):
        load_state(tmp_path)
