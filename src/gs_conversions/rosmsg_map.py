"""The SLAM's own messages (map updates, tracked frames, loop closures) and the map as a
PointCloud2, built and parsed with the same typestore as rosmsg (no rclpy needed)."""
from __future__ import annotations

import numpy as np

from gs_core.loop.closure import LoopClosureResult
from gs_core.loop.pose_graph import Edge
from gs_core.map_sync import MAX_GAUSSIANS, MAX_ID, GaussianBlock, MapDelta
from gs_core.occupancy import OccupancyGrid

from .names import (GAUSSIAN_BLOCK_TYPE, LOOP_CLOSURE_TYPE, MAP_METADATA_TYPE, MAP_UPDATE_TYPE, OCCUPANCY_GRID_TYPE,
                    POINT_CLOUD2_TYPE, POINT_FIELD_TYPE, TRACKED_FRAME_TYPE, WORLD_FRAME)
from .rosmsg import MessageError, header, msg_class, pose_from_msg, pose_msg, time_msg, unsigned_tag
FLOAT32 = 7                            # sensor_msgs/PointField datatypes
# x y z, rgb packed as a float (RViz's convention), then what a splat viewer needs.
CLOUD_FIELDS = ("x", "y", "z", "rgb", "opacity", "scale", "anchor_time")


# --- map updates --------------------------------------------------------------------------
def gaussian_block(block: GaussianBlock):
    return msg_class(GAUSSIAN_BLOCK_TYPE)(
        ids=block.ids.astype(np.uint64), means=block.means.astype(np.float32).reshape(-1),
        log_scales=block.log_scales.astype(np.float32), colors=block.colors.astype(np.float32).reshape(-1),
        opacity_logits=block.opacity_logits.astype(np.float32), anchor_frames=block.anchor_frame.astype(np.int64),
        anchor_times=block.anchor_time.astype(np.float64))


def gaussian_block_from_msg(msg) -> GaussianBlock:
    """Checked: sizes that disagree or non-finite values raise MessageError."""
    n = len(msg.ids)
    if n > MAX_GAUSSIANS:
        raise MessageError("bad_size", f"GaussianBlock of {n} Gaussians (at most {MAX_GAUSSIANS})")
    if n and int(np.max(msg.ids)) >= MAX_ID:
        raise MessageError("bad_value", "GaussianBlock ids must lie below 2^62")
    sizes = {"means": 3 * n, "log_scales": n, "colors": 3 * n, "opacity_logits": n, "anchor_frames": n,
             "anchor_times": n}
    for name, size in sizes.items():
        if len(getattr(msg, name)) != size:
            raise MessageError("bad_size", f"GaussianBlock.{name} has {len(getattr(msg, name))} values for {n} ids")
    # Copies: parsed arrays are read-only views of the message buffer.
    block = GaussianBlock(np.array(msg.ids, dtype=np.int64), np.array(msg.means, np.float32).reshape(n, 3),
                          np.array(msg.log_scales, np.float32), np.array(msg.colors, np.float32).reshape(n, 3),
                          np.array(msg.opacity_logits, np.float32), np.array(msg.anchor_frames, np.int64),
                          np.array(msg.anchor_times, np.float64))
    try:
        block.check()
    except ValueError as exc:
        raise MessageError("bad_value", f"GaussianBlock: {exc}") from exc
    return block


def map_update(delta: MapDelta, stamp_ns: int, frame_id: str = WORLD_FRAME):
    return msg_class(MAP_UPDATE_TYPE)(header=header(stamp_ns, frame_id), version=delta.version,
                                 base_version=delta.base_version, full=delta.full,
                                 added=gaussian_block(delta.added), changed=gaussian_block(delta.changed),
                                 removed_ids=delta.removed.astype(np.uint64), auth_tag=unsigned_tag())


def map_delta_from_msg(msg) -> MapDelta:
    if max(int(msg.version), int(msg.base_version)) >= MAX_ID or len(msg.removed_ids) > MAX_GAUSSIANS or \
            (len(msg.removed_ids) and int(np.max(msg.removed_ids)) >= MAX_ID):
        raise MessageError("bad_value", f"MapUpdate versions {msg.base_version} -> {msg.version} or removed ids "
                                        f"out of range")
    return MapDelta(int(msg.version), int(msg.base_version), bool(msg.full), gaussian_block_from_msg(msg.added),
                    gaussian_block_from_msg(msg.changed), np.array(msg.removed_ids, dtype=np.int64))


# --- tracked frames and loop closures ---------------------------------------------------------
def tracked_frame(rig_frame_msg, T_world_rig: np.ndarray, kind: str | None, stamp_ns: int,
                  frame_id: str = WORLD_FRAME):
    return msg_class(TRACKED_FRAME_TYPE)(header=header(stamp_ns, frame_id), frame=rig_frame_msg,
                                    pose=pose_msg(T_world_rig), kind=kind or "", auth_tag=unsigned_tag())


def loop_closure(result: LoopClosureResult, stamp_ns: int, frame_id: str = WORLD_FRAME):
    indices = sorted(result.poses)
    edge = result.loop_edge.T_ij if result.loop_edge is not None else np.eye(4)
    return msg_class(LOOP_CLOSURE_TYPE)(header=header(stamp_ns, frame_id), frame_i=max(result.partner, 0),
                                   frame_j=result.frame, relative_pose=pose_msg(edge), accepted=result.accepted,
                                   reason=result.reason, frame_indices=np.asarray(indices, dtype=np.uint64),
                                   poses=[pose_msg(result.poses[i]) for i in indices],
                                   correction_m=float(result.correction_m), auth_tag=unsigned_tag())


def loop_result_from_msg(msg) -> LoopClosureResult:
    """The message as the LoopClosureResult it came from (timings and graph stats aside)."""
    accepted, poses = loop_closure_from_msg(msg)
    edge = Edge(int(msg.frame_i), int(msg.frame_j), pose_from_msg(msg.relative_pose), "loop")
    return LoopClosureResult(int(msg.frame_j), int(msg.frame_i), accepted, str(msg.reason), edge,
                             float(msg.correction_m), poses=poses)


def loop_closure_from_msg(msg) -> tuple[bool, dict[int, np.ndarray]]:
    """(accepted, corrected poses by frame index); a bad pose raises MessageError."""
    indices = [int(i) for i in msg.frame_indices]
    if any(i >= MAX_ID for i in indices + [int(msg.frame_i), int(msg.frame_j)]):
        raise MessageError("bad_value", "LoopClosure frame indices must lie below 2^62")
    if len(indices) != len(msg.poses):
        raise MessageError("bad_size", f"LoopClosure has {len(indices)} frame indices and {len(msg.poses)} poses")
    return bool(msg.accepted), {i: pose_from_msg(p) for i, p in zip(indices, msg.poses)}


# --- the map for RViz / Foxglove ------------------------------------------------------------
def map_cloud(block: GaussianBlock, stamp_ns: int, frame_id: str = WORLD_FRAME):
    """A PointCloud2 of the Gaussians: x y z rgb opacity scale anchor_time (all float32)."""
    n = len(block)
    rgb8 = (np.clip(block.colors, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint32)
    packed = ((rgb8[:, 0] << 16) | (rgb8[:, 1] << 8) | rgb8[:, 2]).astype(np.uint32).view(np.float32)
    columns = [block.means[:, 0], block.means[:, 1], block.means[:, 2], packed,
               1.0 / (1.0 + np.exp(-block.opacity_logits)), np.exp(block.log_scales), block.anchor_time]
    table = np.stack([np.asarray(c, dtype=np.float32) for c in columns], axis=1) if n else \
        np.zeros((0, len(CLOUD_FIELDS)), np.float32)
    field = msg_class(POINT_FIELD_TYPE)
    fields = [field(name=name, offset=4 * k, datatype=FLOAT32, count=1) for k, name in enumerate(CLOUD_FIELDS)]
    return msg_class(POINT_CLOUD2_TYPE)(header=header(stamp_ns, frame_id), height=1, width=n, fields=fields,
                                   is_bigendian=False, point_step=4 * len(CLOUD_FIELDS),
                                   row_step=4 * len(CLOUD_FIELDS) * n,
                                   data=np.ascontiguousarray(table).view(np.uint8).reshape(-1), is_dense=True)


def cloud_points(msg) -> dict[str, np.ndarray]:
    """The float32 fields of a PointCloud2 by name (what a subscriber reads)."""
    names = [f.name for f in msg.fields]
    table = np.frombuffer(bytes(msg.data), dtype=np.float32).reshape(int(msg.width) * int(msg.height),
                                                                     int(msg.point_step) // 4)
    return {name: table[:, k] for k, name in enumerate(names)}


def occupancy_grid(grid: OccupancyGrid, stamp_ns: int, frame_id: str = WORLD_FRAME):
    """nav_msgs/OccupancyGrid: row-major from the origin cell, rows along +y (what map_server writes)."""
    height, width = grid.cells.shape
    origin = np.eye(4)
    origin[:2, 3] = grid.origin_xy
    info = msg_class(MAP_METADATA_TYPE)(map_load_time=time_msg(stamp_ns), resolution=float(grid.resolution_m),
                                        width=width, height=height, origin=pose_msg(origin))
    return msg_class(OCCUPANCY_GRID_TYPE)(header=header(stamp_ns, frame_id), info=info,
                                          data=np.ascontiguousarray(grid.cells, dtype=np.int8).reshape(-1))
