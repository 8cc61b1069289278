"""What gs_mapper gives other stacks besides its trajectory: an occupancy grid for nav2, a
render of the map from the newest pose for a viewer, and the map exported on request as a
3DGS PLY or a PCD point cloud."""
from __future__ import annotations

import numpy as np
import pytest

from gs_conversions import names, rosmsg
from gs_core.occupancy import FREE, OCCUPIED
from gs_core.pcd import read_pcd
from gs_core.rig import default_rig
from gs_node.rosutil import message_type
from tests.test_node_boundary import _mapped_frames


@pytest.fixture
def mapper(ros, tmp_path):
    from gs_mapper.node import GsMapper
    ros(["-p", f"out_dir:={tmp_path / 'out'}", "-p", "grid_resolution_m:=0.1",
         "-p", "grid_min_z_m:=-0.3", "-p", "grid_max_z_m:=0.3"])
    node = GsMapper()
    node.on_rig(default_rig(64, 48))
    _mapped_frames(node, 3)
    node._publish_update(0)                 # the map version moves on as after a mapped frame
    yield node
    node.destroy_node()


def _captured(node, publisher: str) -> list[bytes]:
    sent = []
    node._pubs[publisher].publish = sent.append
    return sent


def test_the_grid_marks_the_rooms_walls_occupied_and_the_space_seen_through_free(mapper):
    sent = _captured(mapper, "grid")
    mapper._publish_grid()
    mapper._publish_grid()                   # the map has not changed: no second grid
    assert len(sent) == 1 and mapper.counts["grids_published"] == 1
    grid = rosmsg.deserialize(sent[0], names.OCCUPANCY_GRID_TYPE)
    assert grid.header.frame_id == "map" and grid.info.resolution == pytest.approx(0.1)
    cells = np.asarray(grid.data).reshape(grid.info.height, grid.info.width)
    assert (cells == OCCUPIED).sum() > 20 and (cells == FREE).sum() > (cells == OCCUPIED).sum()
    # The middle camera looked through the cell it stands in.
    rig_xy = mapper.builder.rig.camera_pose(mapper.builder.poses[0], "mid")[:2, 3]
    col, row = np.floor((rig_xy - [grid.info.origin.position.x, grid.info.origin.position.y]) / 0.1).astype(int)
    assert cells[row, col] == FREE
    mapper._publish_update(1)
    mapper.builder.add(*_one_more_frame(mapper))
    mapper._publish_update(2)
    mapper._publish_grid()
    assert len(sent) == 2


def _one_more_frame(mapper):
    from gs_core.sources import simulated
    frame = list(simulated("room", 3.0, None, 4, 64, 48).frames())[3]
    return frame, frame.T_world_rig_gt


def test_the_render_goes_out_only_while_subscribed_and_only_when_something_changed(mapper, monkeypatch):
    sent = _captured(mapper, "render")
    mapper._publish_render()
    assert sent == []                       # nobody subscribes: nothing rendered
    monkeypatch.setattr(mapper._pubs["render"], "get_subscription_count", lambda: 1)
    mapper._publish_render()
    mapper._publish_render()                # same pose, same map: not rendered again
    assert len(sent) == 1 and mapper.counts["renders_published"] == 1
    image = rosmsg.deserialize(sent[0], names.IMAGE_TYPE)
    assert (image.width, image.height, image.encoding) == (64, 48, "rgb8")
    assert image.header.frame_id == names.camera_frame("mid")
    assert np.asarray(image.data).std() > 5.0          # a room, not a blank image


@pytest.mark.parametrize("kind", ["ply", "pcd"])
def test_save_with_a_format_exports_the_map_where_the_state_would_go(mapper, tmp_path, kind):
    from gs_core.gaussian_map import GaussianMap
    map_file = message_type(names.MAP_FILE_TYPE)
    answer = mapper._save_service(map_file.Request(path="export", format=kind), map_file.Response())
    assert answer.success, answer.message
    folder = tmp_path / "out" / "state" / "export"
    assert answer.path == str(folder / f"map.{kind}")
    means = mapper.builder.map.means.detach().numpy()
    if kind == "ply":
        assert np.allclose(GaussianMap.load_ply(folder / "map.ply").means.detach().numpy(), means, atol=1e-6)
        assert (folder / "trajectory.txt").read_text().count("\n") == 1 + 3       # header and frames
    else:
        points = read_pcd(folder / "map.pcd")
        opaque = 1 / (1 + np.exp(-mapper.builder.map.opacity_logits.detach().numpy())) >= 0.1
        assert len(points) == opaque.sum() > 100
        assert np.allclose(np.c_[points["x"], points["y"], points["z"]], means[opaque], atol=1e-6)
    assert not (folder / "mapper_state.pt").exists()      # an export, not a state
    assert mapper.counts["maps_exported"] == 1


def test_an_unknown_format_is_refused_and_only_a_state_loads(mapper):
    map_file = message_type(names.MAP_FILE_TYPE)
    refused = mapper._save_service(map_file.Request(path="x", format="obj"), map_file.Response())
    assert not refused.success and "'obj'" in refused.message
    refused = mapper._load_service(map_file.Request(path="x", format="ply"), map_file.Response())
    assert not refused.success and "only a state loads" in refused.message
    assert mapper.counts["service_refused"] == 2
