"""Saving and resuming the mapper's state (gs_core.state)."""
import pytest
import torch

from gs_core.config import SlamConfig
from gs_core.map_sync import MapPublisher
from gs_core.pipeline import MapBuilder
from gs_core.state import StateError, load_state, save_state

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_a_resumed_builder_goes_on_exactly_as_the_one_that_saved(tmp_path):
    from gs_core.sources import simulated
    source = simulated("room", 3.0, None, 4, 64, 48)
    frames = list(source.frames())
    config = SlamConfig.from_dict({"mapping": {"iterations": 2, "iterations_keyframe": 2}})
    builder = MapBuilder(source.rig, config, torch.device("cpu"))
    publisher = MapPublisher()
    for frame in frames[:3]:
        builder.add(frame, frame.T_world_rig_gt)
    publisher.delta(builder.tracked_map)
    save_state(tmp_path, builder=builder, publisher=publisher)
    state = load_state(tmp_path)
    resumed = state["builder"]
    assert state["publisher"].version == publisher.version == 1
    assert sorted(resumed.poses) == [0, 1, 2] and len(resumed.keyframes.keyframes) == len(builder.keyframes.keyframes)
    for b in (builder, resumed):
        b.add(frames[3], frames[3].T_world_rig_gt)
    for name in ("means", "log_scales", "colors", "opacity_logits"):
        assert torch.equal(getattr(builder.map, name), getattr(resumed.map, name)), name
    # The resumed optimiser is bound to the resumed map's tensors, not to copies.
    bound = {id(p) for group in resumed.mapper.optimizer.param_groups for p in group["params"]}
    assert bound == {id(p) for p in resumed.map.parameters().values()}


def test_missing_and_corrupt_state_files_raise_a_clear_error(tmp_path):
    with pytest.raises(StateError, match="no saved mapper state"):
        load_state(tmp_path)
    (tmp_path / "mapper_state.pt").write_bytes(b"not a state")
    with pytest.raises(StateError, match="cannot read"):
        load_state(tmp_path)
    torch.save({"format": 99}, tmp_path / "mapper_state.pt")
    with pytest.raises(StateError, match="not a rigsplat mapper state"):
        load_state(tmp_path)
