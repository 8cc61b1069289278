"""Map replicas kept in step by versioned deltas; a missed delta is detected and resynced."""
import numpy as np
import pytest
import torch

from gs_core.gaussian_map import GaussianMap
from gs_core.geometry import make_transform
from gs_core.map_sync import MapDelta, MapGap, MapPublisher, MapReplica


def _add(gmap: GaussianMap, count: int, frame: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    gmap.append(torch.tensor(rng.normal(size=(count, 3)), dtype=torch.float32),
                torch.full((count,), -4.0), torch.tensor(rng.random((count, 3)), dtype=torch.float32),
                torch.zeros(count), frame, 100.0 + frame)


def assert_same(replica: MapReplica, owner: GaussianMap) -> None:
    got, want = replica.map, owner
    assert torch.equal(got.ids, want.ids)
    for name in ("means", "log_scales", "colors", "opacity_logits"):
        torch.testing.assert_close(getattr(got, name).detach(), getattr(want, name).detach(), atol=1e-6, rtol=0)
    assert torch.equal(got.anchor_frame, want.anchor_frame)
    torch.testing.assert_close(got.anchor_time, want.anchor_time)


def test_a_replica_follows_additions_changes_removals_and_moves():
    owner, publisher, replica = GaussianMap(), MapPublisher(), MapReplica()
    _add(owner, 50, frame=0, seed=0)
    replica.apply(publisher.delta(owner))
    assert_same(replica, owner)
    assert publisher.delta(owner) is None                       # nothing changed, nothing sent
    with torch.no_grad():
        owner.colors[:10] += 0.05                               # mapping moved some
    owner.keep(torch.arange(len(owner)) % 7 != 3)               # pruning removed some
    _add(owner, 20, frame=1, seed=1)                            # densification added some
    owner.correct_anchor_frames({1: np.eye(4)}, {1: make_transform(np.eye(3), np.array([0.0, 0.1, 0.0]))})
    delta = publisher.delta(owner)
    assert (delta.base_version, delta.version) == (1, 2)
    assert len(delta.added) == 20 and len(delta.removed) == 7 and len(delta.changed) == 10 - 1
    replica.apply(delta)
    assert_same(replica, owner)
    assert replica.version == publisher.version == 2


def test_a_map_taken_from_the_replica_is_left_whole_by_the_next_delta():
    """A tracker renders the map it took while its executor applies the next update: that
    map keeps its size and values (a half-applied delta had grown means and not colours)."""
    owner, publisher, replica = GaussianMap(), MapPublisher(), MapReplica()
    _add(owner, 40, frame=0, seed=0)
    replica.apply(publisher.delta(owner))
    taken = replica.map
    before = {name: getattr(taken, name).detach().clone() for name in ("ids", "means", "colors", "anchor_frame")}
    with torch.no_grad():
        owner.colors[:5] += 0.1
    owner.keep(torch.arange(len(owner)) % 5 != 0)
    _add(owner, 15, frame=1, seed=1)
    owner.correct_anchor_frames({0: np.eye(4)}, {0: make_transform(np.eye(3), np.array([0.1, 0.0, 0.0]))})
    replica.apply(publisher.delta(owner))
    assert_same(replica, owner)
    assert replica.map is not taken
    for name, values in before.items():
        assert torch.equal(getattr(taken, name).detach(), values), name
    assert len({len(getattr(taken, name)) for name in ("means", "log_scales", "colors", "opacity_logits",
                                                       "anchor_frame", "anchor_time", "ids")}) == 1


def test_a_dropped_delta_is_detected_and_a_snapshot_resyncs():
    owner, publisher, replica = GaussianMap(), MapPublisher(), MapReplica()
    _add(owner, 10, frame=0, seed=0)
    replica.apply(publisher.delta(owner))
    _add(owner, 10, frame=1, seed=1)
    publisher.delta(owner)                                      # lost on the way
    _add(owner, 10, frame=2, seed=2)
    with pytest.raises(MapGap):
        replica.apply(publisher.delta(owner))
    assert replica.gaps == 1 and len(replica.map) == 10         # untouched by the delta it refused
    replica.apply(publisher.snapshot(owner))
    assert_same(replica, owner)
    _add(owner, 5, frame=3, seed=3)
    replica.apply(publisher.delta(owner))                       # and it goes on from there
    assert_same(replica, owner)


def test_a_malformed_delta_is_refused_without_touching_the_replica():
    owner, publisher, replica = GaussianMap(), MapPublisher(), MapReplica()
    _add(owner, 10, frame=0, seed=0)
    replica.apply(publisher.delta(owner))
    _add(owner, 3, frame=1, seed=1)
    delta = publisher.delta(owner)
    delta.added.means[1, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        replica.apply(delta)
    bad_shape = MapDelta(3, 2)
    bad_shape.added.ids = np.array([99], dtype=np.int64)
    with pytest.raises(ValueError, match="shape"):
        replica.apply(MapDelta(2, 1, added=bad_shape.added))
    assert len(replica.map) == 10 and replica.version == 1
